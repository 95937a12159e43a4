"""How a node lives as a process: ready in seconds, saying what it waits for, gone within a second of
SIGINT with an exit status that tells the truth, its errors logged as ROS logs them, whatever use_sim_time
says."""

import re
import subprocess
import sys
import time

import pytest

from conftest import EVAL_LEVEL, SEED, run_node, wait_for
from last_ros.data import load_trajectories
from last_ros.nodes.processes import RECORDED, NodeProcess

pytestmark = pytest.mark.ros  # starts nodes

LOG_LINE = r"\[{level}\] \[\d+\.\d+\] \[{name}\]: "  # what rcutils prints: severity, stamp, full node name


@pytest.mark.parametrize("node", ["env_bridge", "recorder", "skill_node", "policy_node"])
def test_a_node_is_ready_in_seconds_and_gone_within_a_second_of_sigint(node, checkpoints, tmp_path):
    """launch sends SIGTERM 5 s after its SIGINT and SIGKILL 10 s later: a node that lingers in
    interpreter finalization turns a run that finished every episode into `exited with status -9`."""
    params = {"env_bridge": {"driver": "policy", "levels": EVAL_LEVEL, "episodes": 2},
              "recorder": {"bag": str(tmp_path / "bag")}}.get(node, {"checkpoint": str(checkpoints["last"])})
    if node in ("skill_node", "policy_node"):  # what any process pays before a model node's own work starts
        floor = time.monotonic()
        subprocess.run([sys.executable, "-c", "import torch, rclpy, last_ros.models"], check=True)
        floor = time.monotonic() - floor
    started = time.monotonic()
    proc = NodeProcess(node, "/life", params)
    wait_for(lambda: any("[INFO]" in x for x in proc.lines), 60, f"{node}'s first line")
    ready = time.monotonic() - started
    if node == "env_bridge":  # nobody answers: it says so, every few seconds
        wait_for(lambda: any("waiting for 1 subscriber(s) of /life/observation (0 so far) and a publisher of "
                             "/life/action (a policy node)" in x for x in proc.lines), 15, "the waiting line")
    interrupted = time.monotonic()
    proc.interrupt()
    status = proc.wait(10)
    gone = time.monotonic() - interrupted
    assert gone < 1.0, f"{node} took {gone:.2f} s to exit after SIGINT"
    if node in ("skill_node", "policy_node"):
        # The checkpoint, the sentence encoder, DDS: 3 s past the imports' floor, measured just before, so the
        # bound holds beside other load (another pytest-xdist worker) as on a quiet machine, where it is 5 s
        # in all (docs/BENCHMARKS.md, bench/node_lifecycle.py). Importing sentence-transformers alone cost 7.
        assert ready < floor + 3.0, f"{node} took {ready:.1f} s to start, {floor:.1f} s of it importing torch"
    if node == "env_bridge":  # two episodes asked for, none played: not a success
        assert status == 1 and any("interrupted before the first episode, waiting for 1 subscriber(s)" in x
                                   for x in proc.lines), proc.lines
    else:
        assert status == 0, proc.lines
    if node == "recorder":
        assert any("nothing recorded" in x for x in proc.lines) and not (tmp_path / "bag").exists()


def test_a_bridge_interrupted_mid_run_reports_what_it_played_and_fails(tmp_path):
    got = []
    rec = NodeProcess("recorder", "/cut", {"bag": str(tmp_path / "bag"), "episodes": 500})
    bridge = NodeProcess("env_bridge", "/cut", {"driver": "expert", "levels": EVAL_LEVEL, "episodes": 500,
                                                "seed": SEED}, on_line=got.append)
    try:
        wait_for(lambda: any(m and int(m.group(1)) >= 3 for m in map(RECORDED.search, rec.lines)), 60,
                 "3 recorded episodes")
        bridge.interrupt()
        assert bridge.wait(10) == 1
    finally:
        bridge.stop()
        rec.stop()
    line = next(x for x in got if "interrupted after" in x)
    played = int(re.search(r"interrupted after (\d+) of 500 episodes", line).group(1))
    assert played >= 3 and "steps/s" in line and "[WARN]" in line
    # the recorder keeps every episode the bridge finished
    assert len(load_trajectories(tmp_path / "bag")) >= played - 1


def test_a_missing_or_foreign_checkpoint_is_refused_before_torch_is_imported(tmp_path):
    """A model node says what is wrong with its checkpoint in its first second, not after the seconds an
    interpreter takes to import torch: the file's absence and a file that is no torch archive need no torch."""
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    code = ("import sys\nfrom last_ros.nodes.model import load_checkpoint_parameter\nfrom last_ros.nodes.parameters import ParameterError\n"
            "for path in sys.argv[1:]:\n"
            "    try:\n        load_checkpoint_parameter(path, 'cpu')\n"
            "    except ParameterError as exc:\n        print(exc)\n"
            "print('torch imported:', 'torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "none.pt"), str(junk), str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [
        f"parameter checkpoint: {tmp_path / 'none.pt'}: no such checkpoint",
        f"parameter checkpoint: {junk}: not a loadable checkpoint (damaged, or not a torch file: not a zip archive)",
        f"parameter checkpoint: {tmp_path / 'checkpoint.pt'}: no such checkpoint",  # a folder: its checkpoint.pt
        "torch imported: False"]


def test_start_up_errors_are_ros_log_lines_with_the_full_node_name(tmp_path):
    cut = tmp_path / "cut.pt"
    cut.write_bytes(b"PK\x03\x04" + b"\0" * 100)  # the start of a zip archive, as a torch file begins
    r = run_node("skill_node", "-r", "__ns:=/e0", "-p", f"checkpoint:={cut}")
    assert r.returncode == 2
    assert re.search(LOG_LINE.format(level="FATAL", name=r"e0\.skill_node") + "parameter checkpoint: ", r.stderr)
    assert re.search(r"not a loadable checkpoint \(damaged, or not a torch file: [^)]*[^ ]\)$", r.stderr.strip()), \
        r.stderr  # its reason whole, not cut off mid-sentence
    r = run_node("policy_node", "-p", "checkpoint:=")  # no value: rcl refuses the arguments themselves
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "[FATAL] [policy_node]: bad --ros-args: Couldn't parse parameter override rule: '-p checkpoint:='" \
        in r.stderr, r.stderr


@pytest.mark.parametrize("node", ["env_bridge", "recorder", "skill_node", "policy_node"])
def test_use_sim_time_is_refused_in_one_line(node, tmp_path):
    """Nothing in a team publishes /clock: with use_sim_time:=true every stamp in the bag was (0, 0) and the
    recorder, which pairs frames with observations by stamp, lost a frame (issue 39, point 3). Every node
    refuses it at start-up, saying why, and starts nothing."""
    r = run_node(node, "-r", "__ns:=/sim", "-p", "use_sim_time:=true", "-p", f"bag:={tmp_path / 'bag'}")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert re.search(LOG_LINE.format(level="FATAL", name=rf"sim\.{node}") + r"parameter use_sim_time:=true: "
                     r"refused\. Nothing in a team publishes /clock", r.stderr), r.stderr[-2000:]
    assert not (tmp_path / "bag").exists()


def test_a_teardown_that_hangs_ends_the_process_with_the_nodes_status():
    """A finished recorder (its bag closed and whole) spun at 100% CPU for minutes inside Fast DDS's
    participant teardown, and its launch never ended. Once a node has finished, a teardown past its bound ends
    the process with the node's own status, saying why; here the teardown is a call that never returns."""
    import time

    code = ("import threading\nfrom last_ros.nodes.spin import bounded_teardown\n"
            "class Node:\n    NAME, status = 'recorder', 3\n"
            "bounded_teardown(Node(), 0.5)\nthreading.Event().wait()  # a teardown that never returns\n")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3 and time.monotonic() - t0 < 30, r.stderr
    assert "[WARN] [recorder]: the DDS teardown did not finish in 0.5 s (a middleware deadlock); exiting without " \
           "it" in r.stderr, r.stderr
