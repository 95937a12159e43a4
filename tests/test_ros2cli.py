"""The nodes driven as a ROS 2 engineer drives them: the real Jazzy `ros2` command line (a system ROS 2, or the
wheels of ../shared/ros2cli that `./last` installs), on real processes. Skipped, saying why, where no `ros2`
is found. Every call passes --no-daemon (a ros2 daemon would outlive the test run) and a --spin-time long enough for its
own node to discover the others on a loaded machine."""

import shutil
import subprocess

import pytest

from conftest import wait_for
from last_ros.nodes.processes import NodeProcess

pytestmark = [pytest.mark.ros, pytest.mark.ros2cli,
              pytest.mark.skipif(shutil.which("ros2") is None, reason="no `ros2` command here (no system ROS 2 "
                                 "and no ../shared/ros2cli): the ros2cli tier needs the real tools")]


def ros2(*args, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(["ros2", *args], capture_output=True, text=True, timeout=timeout)


def state(node: str) -> str:
    r = ros2("lifecycle", "get", "--no-daemon", "--spin-time", "2", node)
    return r.stdout.split(" [")[0].strip() if r.returncode == 0 else ""


@pytest.mark.parametrize("start", ["active", "unconfigured"])
def test_shutdown_from_any_state_ends_the_node(checkpoints, start):
    """`ros2 lifecycle set <node> shutdown` gave `finalized [4]`, yet the node kept its topics and answered
    observations (issue 39, point 1). Now it takes down what it made, frees its model and exits 0."""
    ns = f"/lc_{start}"
    name = "skill_node" if start == "active" else "policy_node"
    proc = NodeProcess(name, ns, {"checkpoint": str(checkpoints["last"]), "autostart": start == "active"})
    try:
        wait_for(lambda: state(f"{ns}/{name}") == start, 120, f"{name} {start}")
        r = ros2("lifecycle", "set", "--no-daemon", "--spin-time", "5", f"{ns}/{name}", "shutdown")
        assert r.returncode == 0 and "Transitioning successful" in r.stdout, r.stdout + r.stderr
        assert proc.wait(30) == 0, proc.lines[-5:]
    finally:
        proc.stop()
    assert any(f"shut down from {start}: finalized, exiting" in x for x in proc.lines), proc.lines[-5:]
    listed = ros2("node", "list", "--no-daemon", "--spin-time", "2").stdout.split()
    assert f"{ns}/{name}" not in listed, listed


def test_ros2_run_refuses_use_sim_time_in_one_line():
    r = ros2("run", "last_ros", "env_bridge", "--ros-args", "-r", "__ns:=/sim2", "-p", "use_sim_time:=true")
    assert r.returncode == 2 and "parameter use_sim_time:=true: refused" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
