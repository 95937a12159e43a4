"""End to end: env_bridge (expert) and recorder as their own processes write a
bag that two independent readers decode to exactly the bot's in-process actions."""

import contextlib
from collections import defaultdict

import numpy as np
import pytest
import yaml

from conftest import LEVELS, SEED, assert_replays
from last_ros.data import load_trajectories
from last_ros.envs import demonstrate

pytestmark = pytest.mark.ros  # records through the nodes


def test_bag_decodes_to_the_bots_actions_with_our_reader(recorded):
    bag, _, _ = recorded
    trajs = load_trajectories(bag)
    assert [(t.provenance.level, t.provenance.seed) for t in trajs] == [
        (lv, SEED + i) for lv in LEVELS for i in range(3)]
    for t in trajs:
        steps, actions, subgoals = demonstrate(t.provenance.level, t.provenance.seed)
        assert t.actions.tolist() == actions
        assert t.subgoals == subgoals and all(subgoals)
        assert t.source == "expert" and t.goal == steps[0].mission
        assert np.array_equal(t.images, np.stack([s.image for s in steps[:-1]]))
        assert t.directions.tolist() == [s.direction for s in steps[:-1]]
        assert np.array_equal(t.final_image, steps[-1].image)
        assert t.success and t.terminated and not t.truncated
        assert t.rewards[-1] == np.float32(steps[-1].reward)
        assert_replays(t)


def test_bag_decodes_identically_with_rosbags(recorded):
    """rosbags: its own metadata.yaml parser, MCAP reader and CDR deserializer."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    bag, _, _ = recorded
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {t: c.msgtype for t, c in conns.items()} == {
            "/t/observation": "last_ros_msgs/msg/Observation", "/t/action": "last_ros_msgs/msg/Action",
            "/t/skill": "last_ros_msgs/msg/Skill", "/t/termination": "last_ros_msgs/msg/Termination",
            "/t/mission": "last_ros_msgs/msg/Mission", "/t/image": "sensor_msgs/msg/Image"}  # no frames without render
        for c in conns.values():
            if c.msgtype.startswith("last_ros_msgs"):
                store.register(get_types_from_msg(c.msgdef.data.split("=" * 80)[0], c.msgtype))
            assert c.ext.offered_qos_profiles[0].reliability.name == "RELIABLE"
        actions, levels, missions = defaultdict(dict), {}, []
        for conn, _, raw in reader.messages(connections=[conns["/t/action"], conns["/t/observation"],
                                                         conns["/t/mission"]]):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == "/t/mission":
                missions.append((msg.episode_id, msg.level, msg.seed, msg.mission))
            elif conn.topic == "/t/action":
                actions[msg.episode_id].setdefault(msg.step, msg.action)
            else:
                levels[msg.episode_id] = (msg.level, msg.seed)
    assert len(actions) == 6
    ours = {t.provenance.episode_id: t for t in load_trajectories(bag)}
    # each episode's mission, named by its episode, level and seed
    assert missions == [(e, t.provenance.level, t.provenance.seed, t.goal) for e, t in sorted(ours.items())]
    for episode_id, by_step in actions.items():
        assert [by_step[s] for s in sorted(by_step)] == ours[episode_id].actions.tolist()
        assert levels[episode_id] == (ours[episode_id].provenance.level, ours[episode_id].provenance.seed)


def test_bag_is_a_rosbag2_folder_with_full_schemas_qos_and_statistics(recorded):
    from mcap.reader import make_reader

    bag, _, _ = recorded
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["version"] == 9
    (mcap_file,) = bag.glob("*.mcap")
    assert meta["relative_file_paths"] == [mcap_file.name]
    with open(mcap_file, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert all(s.encoding == "ros2msg" for s in schemas.values())
        assert "MSG: builtin_interfaces/Time" in schemas["last_ros_msgs/msg/Observation"].data.decode()
        for channel in summary.channels.values():
            assert channel.message_encoding == "cdr"
            qos = yaml.safe_load(channel.metadata["offered_qos_profiles"])
            assert qos[0]["reliability"] == "reliable"
        stats = summary.statistics
        counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
        by_topic = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
        assert {t: counts[t] for t in by_topic} == by_topic
        assert stats.message_count == meta["message_count"] == sum(counts.values())
    trajs = load_trajectories(bag)
    assert counts["/t/action"] == sum(len(t) for t in trajs)
    assert counts["/t/observation"] == sum(len(t) + 1 for t in trajs)
    assert counts["/t/mission"] == 6  # latched and kept: every episode's mission, however fast the run


def test_every_mission_of_a_fast_run_is_recorded(tmp_path):
    """30 one-step-ish episodes as fast as the bot goes: the latched mission topic keeps all 30."""
    from mcap.reader import make_reader

    from conftest import record_pair

    record_pair(tmp_path / "bag", levels=("BabyAI-GoToObjS4-v0",), episodes=30, namespace="/m")
    (path,) = (tmp_path / "bag").glob("*.mcap")
    with open(path, "rb") as f:
        missions = [m for _, channel, m in make_reader(f).iter_messages() if channel.topic == "/m/mission"]
    assert len(missions) == 30 == len(load_trajectories(tmp_path / "bag"))


def test_render_publishes_each_steps_frame_stamped_as_its_observation_and_the_bag_keeps_it(tmp_path):
    """env_bridge render:=true: a sensor_msgs/Image (rgb8) per step on `image`, the frame minigrid renders
    for that step, with its observation's stamp; the recorder keeps them beside the episodes."""
    from mcap_ros2.decoder import DecoderFactory
    from mcap.reader import make_reader

    from conftest import record_pair
    from last_ros.evaluate.video import replay_frames

    level = "BabyAI-GoToObjS4-v0"
    record_pair(tmp_path / "bag", levels=(level,), episodes=2, namespace="/img", render=True)
    (path,) = (tmp_path / "bag").glob("*.mcap")
    obs, frames = {}, {}
    with open(path, "rb") as f:
        for _, channel, message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            stamp = (msg.stamp if channel.topic == "/img/observation" else msg.header.stamp) \
                if channel.topic in ("/img/observation", "/img/image") else None
            if channel.topic == "/img/observation":
                obs[(stamp.sec, stamp.nanosec)] = msg
            elif channel.topic == "/img/image":
                assert msg.encoding == "rgb8" and msg.step == 3 * msg.width
                frames[(stamp.sec, stamp.nanosec)] = np.frombuffer(bytes(msg.data), np.uint8).reshape(
                    msg.height, msg.width, 3)
    assert frames and set(frames) <= set(obs)  # every frame is the picture of one observation
    trajs = {t.provenance.episode_id: t for t in load_trajectories(tmp_path / "bag")}
    assert len(trajs) == 2
    replayed = {e: replay_frames(t) for e, t in trajs.items()}
    for stamp, frame in frames.items():
        o = obs[stamp]
        assert np.array_equal(frame, replayed[o.episode_id][o.step]), (o.episode_id, o.step)
    # a keep-last topic: a recorder that falls behind the bot may miss a frame, never an episode
    assert len(frames) >= 0.5 * sum(len(t) + 1 for t in trajs.values())
    # but not the last one, which comes after the observation that completes the run
    final = max(obs, key=lambda st: (obs[st].episode_id, obs[st].step))
    assert obs[final].terminated and final in frames


class _Bridge:
    """The test's own node on a bridge's topics: it publishes episodes of the bot as a bridge would."""

    def __init__(self, namespace):
        import rclpy
        from last_ros.nodes.qos import qos_profile
        from last_ros_msgs.msg import Action, Mission, Observation

        self.Action, self.Observation, self.Mission = Action, Observation, Mission
        rclpy.init()
        self.node = rclpy.create_node("test_publisher", namespace=namespace)
        self.pubs = {t: self.node.create_publisher(kind, t, qos_profile(t))
                     for t, kind in (("action", Action), ("observation", Observation), ("mission", Mission))}

    def actions(self, episode, actions, subgoals, run="r1", skip=()):
        for i, (action, subgoal) in enumerate(zip(actions, subgoals)):
            if i not in skip:
                self.pubs["action"].publish(self.Action(episode_id=episode, step=i, run_id=run, action=action,
                                                        source="expert", subgoal=subgoal))

    def observations(self, episode, level, seed, steps, actions, run="r1"):
        self.pubs["mission"].publish(self.Mission(episode_id=episode, run_id=run, level=level, seed=seed,
                                                  mission=steps[0].mission))
        for i, step in enumerate(steps):
            self.pubs["observation"].publish(self.Observation(
                episode_id=episode, step=i, run_id=run, level=level, seed=seed, image=step.image.reshape(-1),
                direction=step.direction, last_action=actions[i - 1] if i else -1, mission=step.mission,
                reward=step.reward, terminated=step.terminated, truncated=step.truncated))

    def close(self):
        import rclpy

        self.node.destroy_node()
        rclpy.shutdown()


@contextlib.contextmanager
def _bridge_and_recorder(namespace, bag, episodes):
    """The test's bridge and a real recorder process in `namespace`, once the recorder has subscribed."""
    from conftest import wait_for
    from last_ros.nodes.processes import NodeProcess

    bridge = _Bridge(namespace)
    rec = NodeProcess("recorder", namespace, {"bag": str(bag), "episodes": episodes})
    try:
        wait_for(lambda: all(p.get_subscription_count() >= 1 for p in bridge.pubs.values()), 60,
                 "the recorder's subscriptions")
        yield bridge, rec
    finally:
        rec.stop()
        bridge.close()


def test_actions_that_arrive_before_the_first_observation_are_kept(tmp_path):
    """Topics are not ordered among themselves: a whole episode's actions may reach the recorder before
    the observation that names their run (a first observation resent late). They were refused, the
    episode never completed, and the recording hung; they are held until the run is known."""
    import rclpy

    from conftest import exits

    level, seed = "BabyAI-GoToObjS4-v0", SEED
    steps, actions, subgoals = demonstrate(level, seed)
    with _bridge_and_recorder("/early", tmp_path / "bag", 1) as (bridge, rec):
        bridge.actions(0, actions, subgoals)
        # In the recorder's queue before any observation: acknowledged means received.
        assert bridge.pubs["action"].wait_for_all_acked(rclpy.duration.Duration(seconds=30))
        bridge.observations(0, level, seed, steps, actions)
        assert exits(rec, 30, "after the episode's last observation") == 0, "\n".join(rec.lines)
    assert not any("refusing" in line for line in rec.lines), "\n".join(rec.lines)
    (traj,) = load_trajectories(tmp_path / "bag")
    assert traj.actions.tolist() == actions and traj.subgoals == subgoals


def test_a_mission_of_another_run_is_not_recorded(tmp_path):
    """The mission topic is latched: a recorder that joins late got every mission the topic's publishers
    had sent, another run's included (a bag of one run held 26 of another's). Missions name their run and
    episode now, and a recorder keeps its own run's only."""
    from mcap_ros2.decoder import DecoderFactory
    from mcap.reader import make_reader

    from conftest import exits

    level, seed = "BabyAI-GoToObjS4-v0", SEED
    steps, actions, subgoals = demonstrate(level, seed)
    with _bridge_and_recorder("/mis", tmp_path / "bag", 1) as (bridge, rec):
        bridge.pubs["mission"].publish(bridge.Mission(episode_id=7, run_id="other", level=level, seed=seed + 9,
                                                      mission="another run's mission"))
        bridge.actions(0, actions, subgoals)
        bridge.observations(0, level, seed, steps, actions)
        assert exits(rec, 30, "after the episode's last observation") == 0, "\n".join(rec.lines)
    (path,) = (tmp_path / "bag").glob("*.mcap")
    with open(path, "rb") as f:
        missions = [(m.run_id, m.episode_id, m.mission) for _, c, _, m in
                    make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages() if c.topic == "/mis/mission"]
    assert missions == [("r1", 0, steps[0].mission)]
    assert any("refusing another run's messages on mission" in line for line in rec.lines), rec.lines


def test_an_episode_whose_last_action_message_was_lost_counts_from_the_bridges_word(tmp_path):
    """A policy node killed mid-step can have sent its action to the bridge and not to the recorder (a
    reliable writer that dies cannot resend): the bridge executed it, and its next observation says so.
    The episode waited for that message forever (CI saw a recording cut off so); once a later episode is
    whole the recorder counts it, says which message never came, and the reader rebuilds the action."""
    from conftest import exits

    level = "BabyAI-GoToObjS4-v0"
    episodes = [demonstrate(level, seed) for seed in (SEED, SEED + 1)]
    with _bridge_and_recorder("/lost", tmp_path / "bag", 2) as (bridge, rec):
        for episode, (steps, actions, subgoals) in enumerate(episodes):
            bridge.actions(episode, actions, subgoals, skip={len(actions) - 1} if episode == 0 else ())
            bridge.observations(episode, level, SEED + episode, steps, actions)
        assert exits(rec, 30, "after the second episode's last observation") == 0, "\n".join(rec.lines)
    last = len(episodes[0][1]) - 1
    assert any(f"episode 0: no message came of its actions at steps [{last}]" in x for x in rec.lines), rec.lines
    trajs = sorted(load_trajectories(tmp_path / "bag"), key=lambda t: t.provenance.seed)
    assert [t.actions.tolist() for t in trajs] == [a for _, a, _ in episodes]
    assert trajs[0].subgoals[:last] == episodes[0][2][:last] and trajs[0].subgoals[last] == ""  # not recorded
    assert trajs[0].source == "expert"


def test_the_fast_tiers_bag_holds_what_the_nodes_record(recorded, demo_bag):
    """tests/synthetic.py writes the bot's demonstrations without ROS for the fast tier: the same episodes,
    observations, actions, subgoals and flags as a recording of the same levels and seeds through the nodes."""
    ours, theirs = load_trajectories(demo_bag), load_trajectories(recorded[0])
    key = lambda t: (t.provenance.level, t.provenance.seed)  # noqa: E731
    assert sorted(map(key, ours)) == sorted(map(key, theirs)) and len(ours) == len(LEVELS) * 3
    theirs = {key(t): t for t in theirs}
    for t in ours:
        r = theirs[key(t)]
        assert (t.goal, t.subgoals, t.terminated, t.truncated, t.source) == (r.goal, r.subgoals, r.terminated,
                                                                               r.truncated, r.source)
        for field in ("images", "directions", "actions", "rewards", "final_image"):
            assert np.array_equal(getattr(t, field), getattr(r, field)), (key(t), field)


def test_a_node_killed_after_declaring_its_status_exits_with_it(recorded):
    """Every node logs the status it will exit with once its work is closed, before its teardown (DDS, the
    interpreter), which under load can take longer than its caller waits: a kill of ours after that line
    cut short nothing the run needed, and the declared status stands. A kill before it, or one not ours
    (a crash), is the process's status as before."""
    from last_ros.nodes.processes import DECLARED, exit_status

    _, bridge, rec = recorded
    for node in (bridge, rec):
        declared = [i for i, x in enumerate(node.lines) if DECLARED.search(x)]
        assert len(declared) == 1 and node.lines[declared[0]].endswith("exiting with status 0"), node.lines[-3:]
    lines = list(rec.lines)
    closing = next(i for i, x in enumerate(lines) if "bag closed:" in x)
    assert closing < declared[0]  # its bag was closed before it declared
    assert exit_status(0, lines, killed=False) == 0
    assert exit_status(-9, lines, killed=True) == 0  # killed in its teardown: stands
    assert exit_status(-9, lines[:declared[0]], killed=True) == -9  # killed before it said
    assert exit_status(-9, lines, killed=False) == -9  # a kill not ours: a crash
    assert exit_status(1, lines, killed=False) == 1  # its own failure (a write error)
    failed = [*lines[:declared[0]], lines[declared[0]].replace("status 0", "status 1")]
    assert exit_status(-9, failed, killed=True) == 1
    assert exit_status(None, lines, killed=False) is None  # still running
