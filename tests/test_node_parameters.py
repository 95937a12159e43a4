"""Bad parameters are one clear line at start-up, and lose no data."""

import pytest

from conftest import run_node

pytestmark = pytest.mark.ros  # starts nodes


def test_unknown_level_names_the_level_and_suggests_one():
    r = run_node("env_bridge", "-p", "levels:=BabyAI-GoToLocl-v0")
    assert r.returncode == 2
    assert "unknown BabyAI level 'BabyAI-GoToLocl-v0'" in r.stderr
    assert "BabyAI-GoToLocal-v0" in r.stderr  # the suggestion


def test_unknown_level_in_a_list():
    r = run_node("env_bridge", "-p", "levels:=['BabyAI-GoTo-v0', 'MiniGrid-Empty-5x5-v0']")
    assert r.returncode == 2 and "MiniGrid-Empty-5x5-v0" in r.stderr


def test_bad_driver_and_negative_episodes():
    r = run_node("env_bridge", "-p", "driver:=robot")
    assert r.returncode == 2 and "driver='robot'" in r.stderr
    r = run_node("env_bridge", "-p", "episodes:=-1")
    assert r.returncode == 2 and "episodes=-1" in r.stderr
    r = run_node("env_bridge", "-p", "driver:=expert", "-p", "credit_file:=/tmp/credit")  # paced: policy only
    assert r.returncode == 2 and "credit_file='/tmp/credit': only driver:=policy is paced" in r.stderr, r.stderr


def test_wrong_parameter_type_is_reported():
    r = run_node("env_bridge", "-p", "episodes:=many")
    assert r.returncode == 2 and "episodes" in r.stderr


def test_recorder_refuses_a_folder_with_data_and_leaves_it_alone(tmp_path):
    (tmp_path / "keep.mcap").write_bytes(b"precious")
    r = run_node("recorder", "-p", f"bag:={tmp_path}")
    assert r.returncode == 2 and str(tmp_path) in r.stderr and "not empty" in r.stderr
    assert (tmp_path / "keep.mcap").read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.mcap"]


def test_recorder_bad_compression():
    r = run_node("recorder", "-p", "compression:=gzip", "-p", "bag:=/tmp/never_created_by_last_ros")
    assert r.returncode == 2 and "compression='gzip'" in r.stderr


def test_a_value_outside_its_range_is_one_line(checkpoints):
    r = run_node("skill_node", "-p", f"checkpoint:={checkpoints['last']}", "-p", "window:=-5")
    assert r.returncode == 2 and "parameter window=-5: must be >= 0" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_parameters_are_read_only_once_a_node_runs():
    """Every parameter is read at start-up: a change later is refused, not answered "successful" and ignored."""
    import rclpy
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    from conftest import wait_for
    from last_ros.nodes.processes import NodeProcess

    bridge = NodeProcess("env_bridge", "/ro", {"driver": "external", "episodes": 1, "wait_for_subscribers": 1})
    rclpy.init()
    try:
        node = rclpy.create_node("param_setter")
        client = node.create_client(SetParameters, "/ro/env_bridge/set_parameters")
        wait_for(lambda: client.wait_for_service(timeout_sec=0.1), 60, "env_bridge's parameter service")
        future = client.call_async(SetParameters.Request(parameters=[Parameter("episodes", value=5).to_parameter_msg()]))
        rclpy.spin_until_future_complete(node, future, timeout_sec=30)
        (result,) = future.result().results
        assert not result.successful and "read-only" in result.reason, result
        node.destroy_node()
    finally:
        rclpy.shutdown()
        bridge.stop()


def test_one_parameter_for_one_setting_a_value_or_a_list():
    """`levels` and `seed` each take one value or a list (one per level); nothing overrides anything."""
    r = run_node("env_bridge", "-p", "levels:=['BabyAI-GoTo-v0', 'BabyAI-Pickup-v0']", "-p", "seed:=[5, 6, 7]")
    assert r.returncode == 2 and "parameter seed=[5, 6, 7]: one first seed per level (2), or one for all" in r.stderr
    r = run_node("env_bridge", "-p", "seed:=-3")
    assert r.returncode == 2 and "parameter seed=-3: must be >= 0" in r.stderr
    r = run_node("env_bridge", "-p", "levels:=3")
    assert r.returncode == 2 and "parameter levels=3: expected a str or a list of them" in r.stderr


def test_an_unknown_parameter_is_named_not_silently_ignored():
    r = run_node("env_bridge", "-p", "episdes:=5", "-p", "driver:=robot")  # a typo, then a failure to stop it
    assert r.returncode == 2
    assert "ignoring unknown parameter(s) episdes; this node's: levels, episodes," in r.stderr, r.stderr

