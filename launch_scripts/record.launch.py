"""Record expert demonstrations: one env_bridge (driver:=expert) and a recorder in one namespace.

    ros2 launch last_ros record.launch.py levels:="['BabyAI-GoTo-v0']" episodes:=5

The bridge plays `episodes` per level and exits; the recorder stops by itself
after all of them (levels x episodes) and closes its bag, which ends the launch.
A node that fails (a start-up error included) fails the launch, non-zero; the
recorder writes no bag before its first message. Without ros2cli,
launch_scripts/record_plain.py does the same.
"""

import uuid

import yaml
from launch.actions import LogInfo
from launch_ros.actions import Node

from last_ros.envs.expert import PLANNING_BUDGET
from last_ros.nodes.launching import description, fail_on_error

ARGUMENTS = {
    "namespace": ("", "namespace of both nodes (default: r<the run id's first 8 characters>, one of its own, so that "
                      "two launches never share node names)"),
    "levels": ("['BabyAI-GoToLocal-v0']", "BabyAI level ids, a YAML list"),
    "episodes": ("10", "episodes per level"),
    "seed": ("1000000", "first seed (lower seeds are kept for evaluation)"),
    "bag": ("", "output folder of the bag (must not exist or be empty; default: demos/<namespace>)"),
    "expert_budget": (str(PLANNING_BUDGET), "grid cells the bot's searches may expand per episode (its own work, "
                                           "not seconds); a seed that overruns it is skipped"),
    # A new one per launch: two launches in one namespace each record only their own episodes.
    "run_id": (uuid.uuid4().hex[:12], "the run's id, used by both nodes (default: a new one)"),
}


def nodes(arg):
    levels = yaml.safe_load(arg("levels"))
    levels = [levels] if isinstance(levels, str) else list(levels)  # levels:=BabyAI-GoTo-v0 works too
    episodes = int(arg("episodes"))
    namespace = arg("namespace") or f"r{arg('run_id')[:8]}"
    bag = arg("bag") or f"demos/{namespace.strip('/')}"
    bridge = Node(package="last_ros", executable="env_bridge", namespace=namespace, output="screen",
                  parameters=[{"driver": "expert", "levels": levels, "episodes": episodes,
                               "seed": int(arg("seed")), "expert_budget": int(arg("expert_budget")),
                               "run_id": arg("run_id")}])
    # The recorder counts episodes over all levels.
    recorder = Node(package="last_ros", executable="recorder", namespace=namespace, output="screen",
                    parameters=[{"bag": bag, "episodes": episodes * len(levels), "run_id": arg("run_id")}])
    # Each would wait forever for the other (the bridge for its subscriber, the recorder for its
    # episodes); on success both exit by themselves, which ends the launch.
    return [LogInfo(msg=f"run {arg('run_id')} in namespace /{namespace.strip('/')}, recording to {bag}"), recorder,
            bridge, fail_on_error(recorder), fail_on_error(bridge)]


def generate_launch_description():
    return description(ARGUMENTS, nodes)
