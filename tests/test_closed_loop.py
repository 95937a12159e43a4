"""Step 3 on the live graph: env_bridge, skill_node, policy_node and recorder as their own processes.

The episodes they play are exactly the in-process ones; a policy node killed mid-episode costs that
episode only; stale, duplicate and out-of-order messages are ignored and counted; bad checkpoints and
failed starts are clear errors that leave no bag behind.
"""

import os
import re
import signal
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np

import pytest

from conftest import (EVAL_LEVEL, ROOT, assert_replays, exits, play_team, recorded_counter, run_node, spinning,
                      team_tail, wait_for)
from last_ros.agent import Checkpoint
from last_ros.nodes.processes import NodeProcess
from last_ros.data import load_trajectories
from last_ros.envs.levels import eval_seeds
from last_ros.evaluate import run_in_process
from last_ros.evaluate.graph import GraphRunError, finish_team, start_team

pytestmark = pytest.mark.ros  # every test here starts nodes

SEEDS = eval_seeds(EVAL_LEVEL, 3)


def test_three_nodes_play_the_in_process_episodes_and_the_bag_keeps_their_skills(checkpoints, tmp_path):
    team, trajs = play_team("/cl", checkpoints["last"], True, EVAL_LEVEL, SEEDS.start, len(SEEDS), tmp_path / "bag")
    ckpt = Checkpoint(checkpoints["last"])
    want = run_in_process(ckpt, EVAL_LEVEL, SEEDS)
    assert [t.provenance.seed for t in trajs] == list(SEEDS)
    for t, r in zip(trajs, want):
        assert t.actions.tolist() == r.actions and t.skills.tolist() == r.skills
        assert t.betas.astype(int).tolist() == r.betas and t.success == r.success
        assert t.source == "policy" and set(r.skills) <= set(ckpt.kept)
        assert_replays(t)
    assert any(t.success for t in trajs)
    for name in ("skill_node", "policy_node"):
        assert any(f"answered {sum(len(t) for t in trajs)} steps of 3 episodes; ignored: none" in line
                   for line in team[name].lines), team[name].lines[-3:]


def test_a_model_node_killed_mid_episode_costs_that_episode_only(checkpoints, tmp_path):
    """Kill -9 a model node inside an episode and start another as a launch would respawn it (same run_id): it
    says it cannot join the episode it did not see begin (skill_node: a cannot_join Skill, which policy_node
    passes on; policy_node: a CANNOT_JOIN action), the bridge ends that episode there, truncated, at once (not
    after its action timeout), and the new node plays the next episodes. One team: the skill node is killed in
    episode 0, the policy node in episode 1."""
    level, max_steps, timeout = "BabyAI-MiniBossLevel-v0", 500, 240.0
    ckpt = Checkpoint(checkpoints["last"])
    want = run_in_process(ckpt, level, [0, 1, 2], max_steps=max_steps)
    assert want[0].steps > 200 and want[1].steps > 200  # long enough to be killed in the middle
    got, on_line = recorded_counter()
    watch = _Driver("/kill", observe=True)  # the bridge waits for it: it sees every episode from its first step
    team = start_team("/kill", checkpoints["last"], True, [level], [0], 3, tmp_path / "bag", max_steps=max_steps,
                      action_timeout_s=timeout, on_line=on_line, watchers=1, run_id="k1")
    restarted = {}
    try:
        for episode, killed in enumerate(("skill_node", "policy_node")):
            # the model nodes take 14-27 s to start on a loaded 2-core machine, and CI's was slower still
            wait_for(lambda: any(a.episode_id == episode and a.step >= 5 for a in watch.actions), 180,
                     f"step 5 of episode {episode}", team=team)
            os.kill(team[killed].proc.pid, signal.SIGKILL)
            team[killed].wait()
            killed_at = time.monotonic()
            # its answers go to the next node (policy_node; the bridge), the recorder and the watcher: it answers
            # once all three match
            team[killed] = restarted[killed] = NodeProcess(killed, "/kill", {
                "checkpoint": str(checkpoints["last"]), "run_id": "k1", "wait_for_subscribers": 3})
            wait_for(lambda: sum("truncated at step" in x for x in team["env_bridge"].lines) == episode + 1,
                     timeout / 2, f"episode {episode}'s end", team=team)
            assert time.monotonic() - killed_at < timeout / 2  # the restart, not the action timeout
        assert finish_team(team, lambda: got[0]) == 0, team_tail(team, 12)
    finally:
        _stop(team, watch)
    trajs = sorted(load_trajectories(tmp_path / "bag"), key=lambda t: t.provenance.episode_id)
    assert [t.provenance.seed for t in trajs] == [0, 1, 2]
    for cut, whole in zip(trajs[:2], want):
        assert cut.truncated and not cut.success and 5 <= len(cut) < whole.steps
        assert cut.actions.tolist() == whole.actions[:len(cut)]  # until the kill it was the real policy
    assert trajs[2].actions.tolist() == want[2].actions
    for t in trajs:
        assert_replays(t, max_steps)
    finished = next(x for x in team["env_bridge"].lines if "finished:" in x)
    assert "3 episodes" in finished and "0 truncated for want of an action" in finished
    assert "2 ended by a model node that could not join them" in finished
    for t in trajs[:2]:
        assert any(re.search(rf"episode {t.provenance.episode_id} \({level} seed {t.provenance.seed}\) truncated at "
                             rf"step {len(t)}: a model node that did not see it begin cannot play it", x)
                   for x in team["env_bridge"].lines), team_tail(team, 12)
    # each new node played from the episode after the one it could not join
    assert any(re.search(r"answered \d+ steps of 2 episodes", x) for x in restarted["skill_node"].lines)
    assert any(f"answered {len(trajs[2])} steps of 1 episodes" in x for x in restarted["policy_node"].lines)


def test_a_forged_episode_far_ahead_costs_the_team_nothing(checkpoints, tmp_path):
    """Step 0 of episode 999 under the run's own id, published by another node during episode 0 (before, by
    `ros2 topic pub`, it made every real episode older than the one in force: 5 of 8 truncated for want of an
    action, every node rc 0), then the end of episode 0 at step 2**32 - 1. The model nodes take the first for
    what it is, out of sequence, and the recorder refuses the second; each is counted, the team plays the
    in-process episodes, none truncated, and the recording agrees with the bridge's account."""
    from last_ros.data.account import audit

    ckpt = Checkpoint(checkpoints["last"])
    want = run_in_process(ckpt, EVAL_LEVEL, SEEDS)
    got, on_line = recorded_counter()
    watch = _Driver("/far", observe=True)
    seen = []
    watch.node.create_subscription(watch.Observation, "observation", seen.append, 10)
    team = start_team("/far", checkpoints["last"], True, [EVAL_LEVEL], [SEEDS.start], len(SEEDS), tmp_path / "bag",
                      on_line=on_line, watchers=1, run_id="f1", account=tmp_path / "account.jsonl")
    try:
        wait_for(lambda: any(m.episode_id == 0 and m.step >= 1 for m in seen), 180, "step 1 of episode 0", team=team)
        # once the forger's publisher reaches the team's three subscriptions and its own two: sent before, the
        # recorder once never saw the second forgery under the suite's load
        wait_for(lambda: watch.obs_pub.get_subscription_count() >= 5, 60, "the forger's publisher matched", team=team)
        first = next(m for m in seen if m.episode_id == 0)
        forged = watch.obs(999, 0, SimpleNamespace(image=np.asarray(first.image), direction=first.direction,
                                                   mission=first.mission), run="f1")
        watch.obs_pub.publish(forged)
        forged.episode_id, forged.step, forged.terminated, forged.reward = 0, 2**32 - 1, True, 1.0
        watch.obs_pub.publish(forged)  # and a step past any episode's (its gap checks once ran to 2**32)
        assert finish_team(team, lambda: got[0]) == 0, team_tail(team, 12)
    finally:
        _stop(team, watch)
    trajs = sorted(load_trajectories(tmp_path / "bag"), key=lambda t: t.provenance.episode_id)
    assert [t.actions.tolist() for t in trajs] == [r.actions for r in want]
    assert audit([("bag", trajs, tmp_path / "account.jsonl")]) == ""
    assert "0 truncated for want of an action" in next(x for x in team["env_bridge"].lines if "finished:" in x)
    assert any("1 of impossible steps' messages refused" in x for x in team["recorder"].lines), team_tail(team)
    for name in ("skill_node", "policy_node"):
        assert any("ignored:" in x and "1 out-of-sequence observation" in x for x in team[name].lines), \
            team[name].lines[-3:]


def _stop(team, watch):
    """Every node of the team stopped and the watcher closed, whatever happened."""
    for p in team.values():
        p.stop()
    watch.close()


class _Driver:
    """A node of the test's own: it watches the topics, or plays the bridge (and for policy_node the
    skill node)."""

    def __init__(self, namespace, observe=False):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from last_ros.nodes.qos import qos_profile
        from last_ros_msgs.msg import Action, Observation, Skill

        self.Observation, self.Skill = Observation, Skill
        rclpy.init()
        self.node = rclpy.create_node("test_driver", namespace=namespace)
        self.obs_pub = self.node.create_publisher(Observation, "observation", qos_profile("observation"))
        self.skill_pub = self.node.create_publisher(Skill, "skill", qos_profile("skill"))
        # An observation subscription only when asked: a bridge counts those before it starts.
        self.actions, self.skills = [], []
        if observe:
            self.node.create_subscription(Observation, "observation", lambda m: None, qos_profile("observation"))
        self.node.create_subscription(Action, "action", lambda m: self.actions.append(m), qos_profile("action"))
        self.node.create_subscription(Skill, "skill", lambda m: self.skills.append(m), qos_profile("skill"))
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.stop = threading.Event()
        self.spinner = threading.Thread(target=lambda: [self.executor.spin_once(0.05) for _ in iter(self.stop.is_set, True)])
        self.spinner.start()

    def client(self, name, srv_type=None):
        from lifecycle_msgs.srv import ChangeState

        client = self.node.create_client(srv_type or ChangeState, name)
        wait_for(lambda: client.wait_for_service(timeout_sec=0.1), 60, name)
        return client

    def call(self, client, request):
        future = client.call_async(request)
        wait_for(future.done, 30, f"the answer of {client.srv_name}")
        return future.result()

    def obs(self, episode, step, step_data, last_action=-1, ended=False, run=""):
        return self.Observation(episode_id=episode, step=step, run_id=run, level=EVAL_LEVEL, seed=SEEDS.start,
                                image=step_data.image.reshape(-1), direction=step_data.direction,
                                last_action=last_action, mission=step_data.mission, terminated=ended)

    def close(self):
        import rclpy

        self.stop.set()
        self.spinner.join()
        self.node.destroy_node()
        rclpy.shutdown()


def _ignored(proc) -> str:
    proc.interrupt()
    proc.wait(20)
    return next(x for x in proc.lines if "ignored:" in x).split("ignored: ", 1)[1]


def test_policy_node_joins_by_step_and_counts_what_it_ignores(checkpoints):
    from last_ros.envs import Episode

    ckpt = Checkpoint(checkpoints["last"])
    skills = [3, 3, 5, 5, 5, 2]
    low = ckpt.low_level()
    env = Episode(EVAL_LEVEL)
    views = [env.reset(SEEDS.start)]
    low.reset(0, ckpt.goals(views[0].mission), SEEDS.start)
    want = []
    for t, k in enumerate(skills):  # pi's actions under these skills, in process
        a, _ = low.step(views[t].image[None], [views[t].direction], [k])
        want.append(int(a[0]))
        views.append(env.step(want[-1]))
    policy = NodeProcess("policy_node", "/join", {"checkpoint": str(checkpoints["last"])})
    drv = _Driver("/join")
    try:
        # it offers actions only once a skill publisher exists: ours
        wait_for(lambda: drv.node.count_publishers("/join/action") == 1, 60, "policy_node's action publisher")
        wait_for(lambda: drv.obs_pub.get_subscription_count() == 1, 30, "policy_node's subscriptions")
        drv.obs_pub.publish(drv.obs(9, 4, views[0]))  # an episode it did not see begin
        for t, k in enumerate(skills):
            skill = drv.Skill(episode_id=0, step=t, skill=k, beta=True)
            if t % 2:  # the skill first, and a second copy
                drv.skill_pub.publish(skill)
                drv.skill_pub.publish(skill)
            drv.obs_pub.publish(drv.obs(0, t, views[t], want[t - 1] if t else -1))
            if t == 2:
                drv.obs_pub.publish(drv.obs(0, t, views[t], want[t - 1]))  # duplicate, before its answer
                drv.skill_pub.publish(drv.Skill(episode_id=0, step=t + 2, skill=1, beta=True))  # ahead
                drv.skill_pub.publish(drv.Skill(episode_id=0, step=t + 1, skill=60000, beta=True))  # no such skill
            if not t % 2:
                drv.skill_pub.publish(skill)
            wait_for(lambda: len(drv.actions) == t + 1, 20, f"the action of step {t}")
            if t == 3:
                drv.obs_pub.publish(drv.obs(0, 1, views[1], want[0]))  # stale
                drv.skill_pub.publish(drv.Skill(episode_id=0, step=0, skill=1, beta=True))  # stale
        drv.obs_pub.publish(drv.obs(0, len(skills), views[-1], want[-1], ended=True))
        ignored = _ignored(policy)
    finally:
        policy.stop()
        drv.close()
    assert [(a.episode_id, a.step) for a in drv.actions] == [(0, t) for t in range(len(skills))]
    assert [a.action for a in drv.actions] == want and {a.source for a in drv.actions} == {"policy"}
    counts = {" ".join(part.split()[1:]): int(part.split()[0]) for part in ignored.split(", ")}
    assert counts.pop("ahead skill") == 1 and counts.pop("unseen observation") == 1
    assert counts.pop("malformed skill") == 1
    # A second copy is "duplicate" if it comes before the step is answered, "stale" after: topics race.
    assert counts.pop("duplicate observation", 0) + counts.pop("stale observation", 0) == 2
    assert counts.pop("duplicate skill", 0) + counts.pop("stale skill", 0) == 4 and not counts, ignored


def test_a_managed_policy_node_walks_its_transitions_and_swaps_its_checkpoint_between_episodes(checkpoints,
                                                                                                tmp_path):
    """configure loads, activate answers, deactivate stops answering, cleanup frees; the checkpoint is set
    while unconfigured and refused in any other state. BC plays episode 0, LAST's pi episode 1, one process."""
    from last_ros.envs import Episode
    from lifecycle_msgs.msg import Transition
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    def play(ckpt, skills, n):
        """pi's first n actions in process (with these skills, for a method that has them), and the views."""
        low, env = ckpt.low_level(), Episode(EVAL_LEVEL)
        views = [env.reset(SEEDS.start)]
        low.reset(0, ckpt.goals(views[0].mission), SEEDS.start)
        actions = []
        for t in range(n):
            a, _ = low.step(views[t].image[None], [views[t].direction], *(([skills[t]], [True]) if skills else ()))
            actions.append(int(a[0]))
            views.append(env.step(actions[-1]))
        return actions, views

    skills = [3, 3, 5, 5]
    bc_actions, views = play(Checkpoint(checkpoints["bc"]), None, 4)
    last_actions, last_views = play(Checkpoint(checkpoints["last"]), skills, 4)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    policy = NodeProcess("policy_node", "/mg", {"checkpoint": str(junk), "autostart": False})
    drv = _Driver("/mg")
    node = drv.node
    change = drv.client("/mg/policy_node/change_state")
    setter = drv.client("/mg/policy_node/set_parameters", SetParameters)

    def transition(label):
        return drv.call(change, change.srv_type.Request(transition=Transition(label=label))).success

    def set_checkpoint(path):
        req = SetParameters.Request(parameters=[Parameter("checkpoint", value=str(path)).to_parameter_msg()])
        return drv.call(setter, req).results[0]

    def episode(number, views, actions, skills=None):
        for t in range(len(actions)):
            if skills:
                drv.skill_pub.publish(drv.Skill(episode_id=number, step=t, skill=skills[t], beta=True))
            drv.obs_pub.publish(drv.obs(number, t, views[t], actions[t - 1] if t else -1))
            wait_for(lambda: sum(a.episode_id == number for a in drv.actions) == t + 1, 20, f"step {t}'s action")
        drv.obs_pub.publish(drv.obs(number, len(actions), views[len(actions)], actions[-1], ended=True))
        return [a.action for a in drv.actions if a.episode_id == number]

    try:
        assert not transition("configure")  # a damaged checkpoint: the node stays unconfigured, alive
        assert any("not a loadable checkpoint" in x and "[ERROR]" in x for x in policy.lines)
        assert set_checkpoint(checkpoints["bc"]).successful
        assert transition("configure")
        refused = set_checkpoint(checkpoints["last"])  # inactive, not unconfigured
        assert not refused.successful and "read at configure: deactivate and clean up first" in refused.reason
        assert node.count_publishers("/mg/action") == 0  # configured is not active: nothing answers yet
        assert transition("activate")
        wait_for(lambda: node.count_publishers("/mg/action") == 1, 20, "the action publisher")
        wait_for(lambda: drv.obs_pub.get_subscription_count() == 1, 20, "the observation subscription")
        assert episode(0, views, bc_actions) == bc_actions
        assert transition("deactivate")
        wait_for(lambda: node.count_publishers("/mg/action") == 0, 20, "the action publisher to go")
        assert transition("cleanup") and set_checkpoint(checkpoints["last"]).successful
        assert transition("configure") and transition("activate")
        wait_for(lambda: node.count_publishers("/mg/action") == 1, 20, "the action publisher again")
        wait_for(lambda: drv.obs_pub.get_subscription_count() == 1, 20, "the observation subscription")
        assert episode(1, last_views, last_actions, skills) == last_actions
        ignored = _ignored(policy)
    finally:
        policy.stop()
        drv.close()
    assert any("pi of" in x and "(bc," in x for x in policy.lines) and any("(last," in x for x in policy.lines)
    assert ignored == "none"


def test_the_lifecycle_manager_brings_nodes_up_in_order_and_names_the_one_that_failed(checkpoints, tmp_path):
    """lifecycle_manager, the node, and LifecycleClient, what last-eval swaps checkpoints with: a transition
    that fails, parameters refused, a node that is not there, each named with why."""
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    model = {"checkpoint": str(checkpoints["last"]), "autostart": False}
    nodes = [NodeProcess("skill_node", "/lm", model), NodeProcess("policy_node", "/lm", model),
             NodeProcess("policy_node", "/lm2", {**model, "checkpoint": str(junk)})]
    try:
        up = NodeProcess("lifecycle_manager", "/lm", {"node_names": ["skill_node", "policy_node"]})
        bad = NodeProcess("lifecycle_manager", "/lm2", {"node_names": "policy_node"})
        assert exits(up, 120, "bringing up /lm") == 0 and "active: skill_node, policy_node" in up.lines[-2]
        assert exits(bad, 120, "bringing up /lm2") == 1
        assert "policy_node failed to configure: it is unconfigured (its log says why)" in "\n".join(bad.lines)
        assert any("[ERROR]" in x and "not a loadable checkpoint" in x for x in nodes[2].lines)
        # in order: skill_node was configured (it logs its checkpoint) before policy_node was
        loaded = [next(i for i, x in enumerate(n.lines) if " of " in x and "(last," in x) for n in nodes[:2]]
        stamps = [float(re.search(r"\[(\d+\.\d+)\]", n.lines[i]).group(1)) for n, i in zip(nodes, loaded)]
        assert stamps[0] < stamps[1]
        with spinning("/lm") as node:  # and active: policy_node answers on /lm/action
            wait_for(lambda: node.count_publishers("/lm/action") == 1, 20, "policy_node's action publisher")
        # last-eval's LifecycleClient on the same nodes: each refusal names the node and why
        from last_ros.nodes.lifecycle_manager import LifecycleClient

        client = LifecycleClient("/lm")
        try:
            with pytest.raises(RuntimeError, match="^/lm/policy_node refused its parameters: checkpoint: read at "
                                                   "configure: deactivate and clean up first"):
                client.set(["/lm/policy_node"], {"checkpoint": str(junk)})  # active
            with pytest.raises(RuntimeError, match=r"^/lm2/policy_node failed to configure \(its log says why\)$"):
                client.start(["/lm2/policy_node"], {"checkpoint": str(junk)})
            client.start(["/lm2/policy_node"], {"checkpoint": str(checkpoints["last"])})  # unconfigured: it takes one
            assert any("pi of" in x and "(last," in x for x in nodes[2].lines), nodes[2].lines[-3:]
        finally:
            client.close()
        client = LifecycleClient("/lm", timeout_s=1.0)
        try:
            with pytest.raises(RuntimeError, match="^no service /nowhere/policy_node/change_state within 1 s$"):
                client.transition(["/nowhere/policy_node"], "deactivate")
        finally:
            client.close()
    finally:
        for n in nodes:
            n.stop()


def test_skill_node_answers_each_step_once_and_counts_what_it_ignores(checkpoints):
    from last_ros.envs import Episode

    ckpt = Checkpoint(checkpoints["last"])
    env = Episode(EVAL_LEVEL)
    ep = run_in_process(ckpt, EVAL_LEVEL, [SEEDS.start])[0]
    views = [env.reset(SEEDS.start)] + [env.step(a) for a in ep.actions]
    skill = NodeProcess("skill_node", "/hl", {"checkpoint": str(checkpoints["last"]), "run_id": "r5"})
    drv = _Driver("/hl")
    n = min(6, ep.steps)
    assert n >= 4
    try:
        wait_for(lambda: drv.obs_pub.get_subscription_count() == 1, 60, "skill_node's subscription")
        wait_for(lambda: drv.skill_pub.get_subscription_count() >= 1 and drv.node.count_publishers("/hl/skill") == 2,
                 30, "skill_node's publisher")
        for t in range(n):
            drv.obs_pub.publish(drv.obs(5, t, views[t], ep.actions[t - 1] if t else -1, run="r5"))
            if t == 1:
                drv.obs_pub.publish(drv.obs(5, t, views[t], ep.actions[0], run="r5"))  # duplicate
                drv.obs_pub.publish(drv.obs(5, t + 3, views[t], ep.actions[0], run="r5"))  # ahead
            wait_for(lambda: len(drv.skills) == t + 1, 20, f"the skill of step {t}")
            if t == 2:
                # step 0 of an older episode (late, or forged): it must not reset the node mid-episode
                drv.obs_pub.publish(drv.obs(3, 0, views[0], run="r5"))
                drv.obs_pub.publish(drv.obs(0, 0, views[0], run="another"))  # another team's, same namespace
                bad = drv.obs(5, 3, views[3], ep.actions[2], run="r5")
                bad.direction = 9  # no such direction: ignored, not a crash
                drv.obs_pub.publish(bad)
                bad = drv.obs(5, 3, views[3], ep.actions[2], run="r5")
                bad.image[4] = 6  # no such colour (the grid encoder would read another cell's row): ignored
                drv.obs_pub.publish(bad)
        # unseen (begun before this node started): answered once, "cannot join", so the bridge can end it
        drv.obs_pub.publish(drv.obs(6, 2, views[0], run="r5"))
        wait_for(lambda: len(drv.skills) == n + 1, 20, "the answer to an unseen episode")
        drv.obs_pub.publish(drv.obs(6, 3, views[0], run="r5"))  # and not again
        ignored = _ignored(skill)
    finally:
        skill.stop()
        drv.close()
    played, declined = drv.skills[:n], drv.skills[n:]
    assert [(s.episode_id, s.step) for s in played] == [(5, t) for t in range(n)] and not any(s.cannot_join for s in played)
    assert [s.skill for s in played] == ep.skills[:n] and [int(s.beta) for s in played] == ep.betas[:n]
    assert all(len(s.skill_probs) == ckpt.config.K for s in played)
    assert [(s.episode_id, s.step, s.cannot_join) for s in declined] == [(6, 2, True)]
    assert ignored == ("1 ahead observation, 1 foreign observation, 2 malformed observation, 2 stale observation, "
                       "2 unseen observation")


def test_bad_checkpoints_are_clear_errors_at_start_up(checkpoints, tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    for node in ("skill_node", "policy_node"):
        r = run_node(node, "-p", f"checkpoint:={junk}")
        assert r.returncode == 2 and f"{junk}: not a loadable checkpoint" in r.stderr, r.stderr
        r = run_node(node, "-p", f"checkpoint:={tmp_path / 'none.pt'}")
        assert r.returncode == 2 and "no such checkpoint" in r.stderr
        r = run_node(node)
        assert r.returncode == 2 and "parameter checkpoint: required" in r.stderr
    r = run_node("skill_node", "-p", f"checkpoint:={checkpoints['bc']}")
    assert r.returncode == 2 and "has no skills; run policy_node alone" in r.stderr
    # one rule wherever a checkpoint is taken: a training folder means its checkpoint.pt
    folder = checkpoints["last"].parent
    assert Checkpoint(folder).path == checkpoints["last"]
    node = NodeProcess("skill_node", "/folder", {"checkpoint": str(folder)})
    try:
        wait_for(lambda: any(f"p of {checkpoints['last']} (last," in x for x in node.lines), 60, "the folder's checkpoint")
    finally:
        assert node.stop() == 0


def test_a_team_whose_node_fails_at_start_up_fails_and_leaves_no_bag(checkpoints, tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    team = start_team("/bad", junk, True, [EVAL_LEVEL], [0], 2, tmp_path / "bag")
    with pytest.raises(GraphRunError, match=r"(?s)(skill|policy)_node exited with status 2.*not a loadable checkpoint"):
        finish_team(team, lambda: 0)
    assert not (tmp_path / "bag").exists()
    # the plain launcher, with a level the bridge refuses
    r = subprocess.run([sys.executable, str(ROOT / "launch_scripts" / "eval_plain.py"), "--checkpoint",
                        str(checkpoints["bc"]), "--levels", "BabyAI-Nope-v0", "--bag", str(tmp_path / "bag2")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "unknown BabyAI level 'BabyAI-Nope-v0'" in r.stdout + r.stderr
    assert not (tmp_path / "bag2").exists()


@pytest.mark.parametrize("node", ["env_bridge", "recorder", "skill_node", "policy_node"])
def test_help_prints_the_parameters_and_runs_nothing(node, tmp_path):
    from last_ros.nodes.processes import executable

    r = subprocess.run([str(executable(node)), "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and f"usage: ros2 run last_ros {node}" in r.stdout
    assert {"env_bridge": "action_timeout_s", "recorder": "compression", "skill_node": "checkpoint",
            "policy_node": "greedy"}[node] in r.stdout
    assert not list(tmp_path.iterdir())  # no bag folder, nothing at all
    lines = r.stdout.splitlines()
    for line in lines[lines.index("parameters:") + 1:]:
        assert line.count("default") == 1, line  # said once, by --help itself
