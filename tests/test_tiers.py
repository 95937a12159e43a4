"""The suite's tiers keep their promise: a test outside the ros tier starts no node, nor does any process it
starts (tests/conftest.py marks the test in the environment, nodes.processes.executable refuses)."""

import subprocess
import sys

import pytest

from last_ros.nodes.processes import NodeProcess


def test_a_test_outside_the_ros_tier_starts_no_node_here_or_in_its_children():
    here = r"test_tiers.py::test_a_test_outside_the_ros_tier_starts_no_node_here_or_in_its_children starts nodes"
    with pytest.raises(RuntimeError, match=rf"env_bridge not started: .*{here}.*pytest.mark.ros"):
        NodeProcess("env_bridge", "/tiers", {"episodes": 1})
    child = subprocess.run([sys.executable, "-c", "from last_ros.nodes.processes import executable; "
                            "executable('recorder')"], capture_output=True, text=True, timeout=60)
    assert child.returncode != 0 and "recorder not started" in child.stderr and here in child.stderr, child.stderr
