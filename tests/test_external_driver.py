"""env_bridge driven from another process, as a policy node would drive it:
it steps on the answer to the current (episode, step) and ignores the rest."""

import re
import threading

import pytest

from conftest import SEED, assert_replays, exits, spinning, wait_for
from last_ros.nodes.processes import NodeProcess
from last_ros.data import load_trajectories
from last_ros.envs import demonstrate

pytestmark = pytest.mark.ros  # starts nodes

LEVEL = "BabyAI-GoToLocal-v0"


def test_lockstep_ignores_stale_and_duplicate_actions(tmp_path):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from last_ros.nodes.qos import qos_profile
    from last_ros_msgs.msg import Action, Observation

    expected = [demonstrate(LEVEL, SEED + i)[1] for i in range(2)]
    rclpy.init()
    node = rclpy.create_node("test_driver", namespace="/ext")
    seen, sent = [], {"stale": 0, "duplicate": 0}
    pub = node.create_publisher(Action, "action", qos_profile("action"))

    def on_obs(msg):
        seen.append((msg.episode_id, msg.step, msg.terminated or msg.truncated))
        if msg.terminated or msg.truncated:
            return
        episode = msg.episode_id  # the bridge counts episodes from 0
        answer = Action(episode_id=episode, step=msg.step, run_id=msg.run_id, action=expected[episode][msg.step],
                        source="policy")
        if msg.step == 1 and episode == 0:
            pub.publish(Action(episode_id=episode + 7, step=msg.step, run_id=msg.run_id, action=0, source="policy"))
            sent["stale"] += 1
            # an answer to a step that has not come yet: ignored, and not what the bag holds for step 2
            wrong = (expected[episode][2] + 1) % 3
            pub.publish(Action(episode_id=episode, step=2, run_id=msg.run_id, action=wrong, source="policy"))
            sent["future"] = 1
            # no such action (a damaged or forged message): ignored and counted, the bridge goes on
            pub.publish(Action(episode_id=episode, step=msg.step, run_id=msg.run_id, action=200, source="policy"))
        pub.publish(answer)
        if msg.step == 0:
            pub.publish(Action(episode_id=episode, step=0, run_id=msg.run_id, action=1, source="policy"))  # late duplicate
            sent["duplicate"] += 1

    node.create_subscription(Observation, "observation", on_obs, qos_profile("observation"))
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    stop = threading.Event()
    spinner = threading.Thread(target=lambda: [executor.spin_once(0.05) for _ in iter(stop.is_set, True)])
    spinner.start()
    rec = NodeProcess("recorder", "/ext", {"bag": str(tmp_path / "bag"), "episodes": 2})
    # The bridge starts once its observation has both subscribers; the recorder must hear our actions
    # from the first one on too, which a loaded machine may match later than its observation.
    wait_for(lambda: pub.get_subscription_count() >= 1, 60, "the recorder's action subscription")
    bridge = NodeProcess("env_bridge", "/ext", {"driver": "external", "levels": LEVEL, "episodes": 2, "seed": SEED,
                                                "wait_for_subscribers": 2})
    try:
        assert bridge.wait(60) == 0, "\n".join(bridge.lines)
        wait_for(lambda: sum(done for *_, done in seen) == 2, 10, "both terminal observations")
        assert exits(rec, 60, "after both terminal observations") == 0, "\n".join(rec.lines)
    finally:
        bridge.stop()
        rec.stop()
        stop.set()
        spinner.join()
        node.destroy_node()
        rclpy.shutdown()
    ignored = sent["stale"] + sent["duplicate"] + sent["future"]
    finished = next(line for line in bridge.lines if "finished:" in line)
    assert re.search(rf"{ignored} stale or duplicate actions ignored, 1 malformed actions ignored", finished), finished
    assert f"{sum(map(len, expected))} steps" in finished and "2 successes" in finished
    # every step was answered exactly once, in order
    assert [(e, s) for e, s, _ in seen] == [(e, s) for e in range(2) for s in range(len(expected[e]) + 1)]
    # the bag holds what the environment executed, and replays
    trajs = load_trajectories(tmp_path / "bag")
    assert [t.actions.tolist() for t in trajs] == expected
    for t in trajs:
        assert_replays(t)


def test_a_policy_that_stops_answering_costs_a_bounded_wait_and_fails_the_run():
    """The policy answers three steps, then goes: the episode ends truncated after action_timeout_s, the
    bridge waits policy_wait_s for another policy before the next episode, then ends the run, failed (it
    waited without bound: 11 minutes, until the policy came back)."""
    from last_ros.nodes.qos import qos_profile
    from last_ros_msgs.msg import Action, Observation

    with spinning("/gone", "test_policy") as node:
        pub = [node.create_publisher(Action, "action", qos_profile("action"))]
        answered = []

        def on_obs(msg):
            if pub and not (msg.terminated or msg.truncated):
                pub[0].publish(Action(episode_id=msg.episode_id, step=msg.step, run_id=msg.run_id, action=2,
                                      source="policy"))
                answered.append(msg.step)

        node.create_subscription(Observation, "observation", on_obs, qos_profile("observation"))
        bridge = NodeProcess("env_bridge", "/gone", {"driver": "policy", "levels": "BabyAI-MiniBossLevel-v0",
                                                     "episodes": 3, "action_timeout_s": 1.0, "policy_wait_s": 2.0})
        try:
            wait_for(lambda: len(answered) >= 3, 60, "three answered steps")
            node.destroy_publisher(pub.pop())  # the policy goes
            assert exits(bridge, 30, "after the policy went") == 1
        finally:
            bridge.stop()
    lines = "\n".join(bridge.lines)
    assert re.search(r"episode 0 \(BabyAI-MiniBossLevel-v0 seed 0\) truncated at step \d+: no action within 1 s", lines)
    assert "no policy to answer: waiting up to 2 s" in lines
    assert "no policy answered for 2 s: ending the run after 1 episodes" in lines, lines
