"""Bad parameters are one clear line at start-up, and lose no data."""

import pytest

from conftest import run_node

pytestmark = pytest.mark.ros  # starts nodes


def test_unknown_level_names_the_level_and_suggests_one():
    r = run_node("env_bridge", "-p", "level:=BabyAI-GoToLocl-v0")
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
