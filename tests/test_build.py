"""The colcon build: package types, executables where `ros2 run` looks, interfaces."""

import os
import subprocess

import numpy as np
import pytest

from conftest import ROOT

pytestmark = pytest.mark.ros  # every test here needs the colcon build or starts nodes


def test_colcon_sees_an_ament_python_package_and_an_interface_package():
    out = subprocess.run(["colcon", "list", "--base-paths", ".", "msg_schemas"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    rows = {line.split()[0]: line.split()[-1] for line in out.splitlines()}
    assert rows == {"last_ros": "(ros.ament_python)", "last_ros_msgs": "(ros.ament_cmake)"}


def test_one_executable_per_node_where_ros2_run_finds_it():
    from last_ros.nodes.processes import executable

    for node in ("env_bridge", "recorder", "skill_node", "policy_node"):
        path = executable(node)  # <prefix of last_ros>/lib/last_ros/<node>, via the ament index
        assert path == ROOT / "install" / "last_ros" / "lib" / "last_ros" / node
        assert os.access(path, os.X_OK)


def test_generated_messages_round_trip_through_cdr():
    from rclpy.serialization import deserialize_message, serialize_message

    from last_ros_msgs.msg import Action, Observation, Skill

    obs = Observation(episode_id=3, step=7, level="BabyAI-GoTo-v0", seed=1_000_123,
                      image=np.arange(147, dtype=np.uint8), direction=2, mission="go to the red ball",
                      reward=0.5, terminated=True)
    back = deserialize_message(serialize_message(obs), Observation)
    assert back == obs
    act = Action(episode_id=3, step=7, action=Action.TOGGLE, source="expert", subgoal="Open")
    assert deserialize_message(serialize_message(act), Action) == act
    skill = Skill(episode_id=1, step=2, skill=42, beta=True, skill_probs=[0.25] * 4, beta_prob=0.9)
    assert deserialize_message(serialize_message(skill), Skill).skill == 42


def test_schema_text_carries_every_nested_definition():
    from last_ros.data.schemas import SEPARATOR, ros2msg_schema

    text = ros2msg_schema("last_ros_msgs/msg/Observation")
    assert text.startswith("# One environment step")
    assert f"{SEPARATOR}\nMSG: builtin_interfaces/Time\n" in text
    assert text.count("MSG: ") == 1


def test_relative_paths_mean_the_callers_folder(tmp_path):
    """./last run changes to the repository to set up, then runs the command where it was typed."""
    r = subprocess.run([str(ROOT / "last"), "run", "pwd"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == str(tmp_path)
