"""Run a trained checkpoint on the live graph: env_bridge (driver:=policy), skill_node, policy_node (+ recorder).

skill_node and policy_node are managed (lifecycle) nodes that configure (load
the checkpoint) and activate themselves, or with autostart:=false wait for you
(or a lifecycle_manager) to drive them; the bridge starts once they answer.
Each launch runs in a namespace of its own unless `namespace` is given (two
launches given one keep to their own run ids, but share node names).

    ros2 launch last_ros eval.launch.py checkpoint:=runs/demo/last/checkpoint.pt \
        levels:="['BabyAI-BossLevel-v0']" episodes:=10 bag:=runs/eval_bags/w0

Seeds come from each level's own evaluation block (last_ros/envs/levels.py)
unless `seed` is given. skill_node runs only for a method with skills (not BC).
With `bag`, a recorder keeps every episode with the skills it ran under. The
launch ends when the bridge has played its episodes (and the recorder has
them all), and fails (non-zero) if any node fails, a start-up error included;
nothing is recorded then. Without ros2cli, launch_scripts/eval_plain.py does the same.
"""

import uuid

import yaml
from launch.actions import LogInfo, RegisterEventHandler, Shutdown
from launch.event_handlers import OnProcessExit
from launch_ros.actions import Node

from last_ros.nodes.launching import description, fail_on_error

ARGUMENTS = {
    "namespace": ("", "namespace of the nodes (default: e<the run id's first 8 characters>, one of its own, so that "
                      "two launches never share node names; namespace:=e0 for viewers/foxglove_eval_layout.json)"),
    "checkpoint": ("", "a last-train checkpoint.pt"),
    "levels": ("['BabyAI-BossLevel-v0']", "BabyAI level ids, a YAML list"),
    "episodes": ("10", "episodes per level"),
    "seed": ("-1", "first seed of every level (-1: each level's own evaluation seeds)"),
    "bag": ("", "output folder of a bag of the episodes (new or empty); empty: no recorder"),
    "device": ("cpu", "torch device of the model nodes"),
    "greedy": ("true", "most likely skills and actions; false samples them"),
    "max_steps": ("0", "step limit per episode (0: each level's own)"),
    "action_timeout_s": ("30.0", "an episode whose action does not come in this time ends truncated"),
    "autostart": ("true", "true: skill_node and policy_node configure (load the checkpoint) and activate "
                          "themselves; false: they wait unconfigured and their transitions are yours to drive "
                          "(ros2 lifecycle set <namespace>/<node> configure, then activate; or a lifecycle_manager)"),
    "render": ("true", "the bridge publishes each step's frame on <namespace>/image (sensor_msgs/Image) for a "
                       "viewer, and a recorder keeps it; false: faster, smaller bags"),
    # A new one per launch: two launches in one namespace each answer and record only their own episodes.
    "run_id": (uuid.uuid4().hex[:12], "the run's id, used by every node of the team (default: a new one)"),
}


def nodes(arg):
    from last_ros.envs.levels import eval_seeds
    from last_ros.models.checkpoint import load_checkpoint

    levels = yaml.safe_load(arg("levels"))
    levels = [levels] if isinstance(levels, str) else list(levels)
    episodes, seed, bag = int(arg("episodes")), int(arg("seed")), arg("bag")
    skills = load_checkpoint(arg("checkpoint"))["method"]["skills"]  # a bad checkpoint fails here, clearly
    run_id = arg("run_id")
    namespace = arg("namespace") or f"e{run_id[:8]}"
    model = {"checkpoint": arg("checkpoint"), "device": arg("device"), "greedy": arg("greedy").lower() == "true",
             "run_id": run_id, "wait_for_subscribers": 2 if bag else 1,  # the next node, and the recorder
             "autostart": arg("autostart").lower() == "true"}
    team = []
    if bag:
        team.append(Node(package="last_ros", executable="recorder", namespace=namespace, output="screen",
                         parameters=[{"bag": bag, "episodes": episodes * len(levels), "run_id": run_id}]))
    if skills:
        team.append(Node(package="last_ros", executable="skill_node", namespace=namespace, output="screen",
                         parameters=[model]))
    team.append(Node(package="last_ros", executable="policy_node", namespace=namespace, output="screen",
                     parameters=[model]))
    bridge = Node(package="last_ros", executable="env_bridge", namespace=namespace, output="screen", parameters=[{
        "driver": "policy", "levels": levels, "episodes": episodes,
        "seed": [seed if seed >= 0 else eval_seeds(lv, episodes).start for lv in levels],
        "max_steps": int(arg("max_steps")), "action_timeout_s": float(arg("action_timeout_s")),
        "wait_for_subscribers": len(team), "run_id": run_id, "render": arg("render").lower() == "true"}])
    # The run is over when the recorder has every episode, or (without one) when the bridge is done.
    last = team[0] if bag else bridge
    return [LogInfo(msg=f"run {run_id} in namespace /{namespace.strip('/')}"), *team, bridge,
            *(fail_on_error(n) for n in [*team, bridge]),
            RegisterEventHandler(OnProcessExit(target_action=last, on_exit=lambda event, _: (
                [Shutdown(reason="episodes done")] if not event.returncode else None)))]


def generate_launch_description():
    return description(ARGUMENTS, nodes)
