"""The nodes driven as a ROS 2 engineer drives them: the real Jazzy `ros2` command line (a system ROS 2, or the
wheels of ../shared/ros2cli that `./last` installs), on real processes. Skipped, saying why, where no `ros2`
is found. Every call passes --no-daemon (a ros2 daemon would outlive the test run) and a short --spin-time, again until its
own node has discovered the one it names (`found`)."""

import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor

import pytest

from conftest import wait_for
from last_ros.nodes.processes import NodeProcess

pytestmark = [pytest.mark.ros, pytest.mark.ros2cli,
              pytest.mark.skipif(shutil.which("ros2") is None, reason="no `ros2` command here (no system ROS 2 "
                                 "and no ../shared/ros2cli): the ros2cli tier needs the real tools")]


def ros2(*args, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(["ros2", *args], capture_output=True, text=True, timeout=timeout)


def state(node: str) -> str:
    r = ros2("lifecycle", "get", "--no-daemon", "--spin-time", "1", node)
    return r.stdout.split(" [")[0].strip() if r.returncode == 0 else ""


def found(*args) -> subprocess.CompletedProcess:
    """`ros2 <args>` (a verb that takes --no-daemon and --spin-time) with a one-second discovery, again until its
    node found the one it names: a longer fixed spin costs every call its full length."""
    last = []

    def answered():
        last[:] = [ros2(*args[:2], "--no-daemon", "--spin-time", "1", *args[2:])]
        return "Node not found" not in last[0].stdout + last[0].stderr
    wait_for(answered, 60, " ".join(args))
    return last[0]


def test_shutdown_from_active_ends_the_node(checkpoints):
    """`ros2 lifecycle set <node> shutdown` gave `finalized [4]`, yet the node kept its topics and answered
    observations (issue 39, point 1). Now it takes down what it made, frees its model and exits 0 (from
    unconfigured too: the next test)."""
    ns, name, start = "/lc_active", "skill_node", "active"
    proc = NodeProcess(name, ns, {"checkpoint": str(checkpoints["last"])})
    try:
        wait_for(lambda: state(f"{ns}/{name}") == start, 120, f"{name} {start}")
        r = found("lifecycle", "set", f"{ns}/{name}", "shutdown")
        assert r.returncode == 0 and "Transitioning successful" in r.stdout, r.stdout + r.stderr
        assert proc.wait(30) == 0, proc.lines[-5:]
    finally:
        proc.stop()
    assert any(f"shut down from {start}: finalized, exiting" in x for x in proc.lines), proc.lines[-5:]
    listed = ros2("node", "list", "--no-daemon", "--spin-time", "2").stdout.split()
    assert f"{ns}/{name}" not in listed, listed


@pytest.mark.parametrize("node", ["env_bridge", "recorder", "skill_node", "policy_node", "lifecycle_manager"])
def test_ros2_run_finds_every_node(node, tmp_path):
    r = subprocess.run(["ros2", "run", "last_ros", node, "--help"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and f"usage: ros2 run last_ros {node}" in r.stdout, r.stdout + r.stderr
    assert not list(tmp_path.iterdir())


def test_ros2_run_refuses_use_sim_time_in_one_line():
    r = ros2("run", "last_ros", "env_bridge", "--ros-args", "-r", "__ns:=/sim2", "-p", "use_sim_time:=true")
    assert r.returncode == 2 and "parameter use_sim_time:=true: refused" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr


def test_two_record_launches_at_once_each_take_a_namespace_and_a_bag_of_their_own(tmp_path):
    """Two launches with the defaults shared node names in one namespace (`ros2 node list` warned, and `ros2
    param get` of one team answered for the other), and the README's record step failed because the step
    before had written demos/w0 (issue 39, points 4 and 5). Each launch now takes namespace r<run id> and
    bag demos/<namespace> unless given others."""
    import re

    from last_ros.data import load_trajectories

    cmd = ["ros2", "launch", "last_ros", "record.launch.py", "levels:=['BabyAI-GoToLocal-v0']", "episodes:=3"]
    procs = [subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=240)[0] for p in procs]
    # the whole of each launch's output (a list would be shortened in the report): once under the suite's
    # load one launch returned 1 with both its processes "finished cleanly", and the shortened report hid why
    assert [p.returncode for p in procs] == [0, 0], "\n\n".join(f"launch {i}, rc {p.returncode}:\n{o}"
                                                             for i, (p, o) in enumerate(zip(procs, outs)))
    spaces = [re.search(r"in namespace /(r[0-9a-f]{8}), recording to demos/\1", o).group(1) for o in outs]
    assert spaces[0] != spaces[1]
    for ns in spaces:
        trajs = load_trajectories(tmp_path / "demos" / ns)
        assert len(trajs) == 3 and all(t.source == "expert" for t in trajs)
    assert sorted(p.name for p in (tmp_path / "demos").iterdir()) == sorted(spaces)


def test_a_configure_that_fails_after_start_up_is_an_error_and_the_node_lives_on(checkpoints):
    """`ros2 param set` of the checkpoint is refused while active, with the reason; swapped in the right
    order to a BC checkpoint, which has no skills, the configure fails: logged ERROR, not FATAL (before: FATAL,
    though the node lives on), and the node stays, unconfigured, ready for another (issue 39, point 6), until
    it is shut down from there."""
    node = "/cf/skill_node"
    proc = NodeProcess("skill_node", "/cf", {"checkpoint": str(checkpoints["last"])})

    def lifecycle(transition):
        return found("lifecycle", "set", node, transition)

    def param_set(path):
        return found("param", "set", node, "checkpoint", str(path))
    try:
        wait_for(lambda: state(node) == "active", 120, "skill_node active")
        refused = param_set(checkpoints["bc"])
        assert "Setting parameter failed: checkpoint: read at configure: deactivate " \
            "and clean up first (the node is active)" in refused.stderr, refused.stdout + refused.stderr
        assert lifecycle("deactivate").returncode == 0 and lifecycle("cleanup").returncode == 0
        assert "Set parameter successful" in param_set(checkpoints["bc"]).stdout
        failed = lifecycle("configure")  # ros2cli exits 0 either way: its words tell
        assert "Transitioning failed" in failed.stderr, failed.stdout + failed.stderr
        wait_for(lambda: any("has no skills" in x for x in proc.lines), 30, "the configure's error")
        assert proc.poll() is None
        # and shut down from unconfigured (its closing line says from where), it exits too
        assert "Transitioning successful" in lifecycle("shutdown").stdout and proc.wait(30) == 0
    finally:
        proc.stop()
    line = next(x for x in proc.lines if "has no skills" in x)
    assert "[ERROR]" in line and "[FATAL]" not in line, line
    assert any("shut down from unconfigured: finalized, exiting" in x for x in proc.lines), proc.lines[-5:]


def test_the_image_names_its_frame(tmp_path):
    """`ros2 topic echo --once` of a bridge's image: its frame_id was empty; it is babyai_grid (the level's
    grid from above, env_bridge.FRAME)."""
    from conftest import spinning
    from last_ros.nodes.qos import qos_profile
    from last_ros_msgs.msg import Action, Observation

    seen = []
    with spinning("/img", "driver") as node:
        node.create_subscription(Observation, "observation", seen.append, qos_profile("observation"))
        act = node.create_publisher(Action, "action", qos_profile("action"))
        bridge = NodeProcess("env_bridge", "/img", {"driver": "external", "render": True, "run_id": "i1",
                                                    "episodes": 1, "max_steps": 8})
        echo = subprocess.Popen(["ros2", "topic", "echo", "--once", "--no-daemon", "/img/image",
                                 "sensor_msgs/msg/Image", "--field", "header.frame_id"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            def up():  # a first step, and the echo listening or done: the reset's frame may be all it needs
                if echo.poll() not in (None, 0):
                    raise AssertionError(f"ros2 topic echo exited {echo.returncode}: {echo.communicate()}")
                return seen and (node.count_subscribers("/img/image") >= 1 or echo.poll() == 0)
            wait_for(up, 60, lambda: f"the echo (subscribers of /img/image: {node.count_subscribers('/img/image')}) "
                     f"and a first step ({len(seen)} observations)", team={"env_bridge": bridge})
            step = 0
            while echo.poll() is None and step < 8:  # each action makes a frame, until the echo has one
                act.publish(Action(episode_id=0, step=step, run_id="i1", action=0))
                step += 1
                wait_for(lambda: any(m.step == step for m in seen) or echo.poll() is not None, 30, f"step {step}")
            out, err = echo.communicate(timeout=30)
        finally:
            if echo.poll() is None:
                echo.kill()
            bridge.stop()
    assert out.strip().splitlines()[0] == "babyai_grid", out + err


def test_eval_launch_with_autostart_false_waits_for_its_transitions(checkpoints, tmp_path):
    """autostart:=false hands the model nodes' transitions to the user: they wait unconfigured, the bridge
    waits for them, and once `ros2 lifecycle set` configures and activates both, the launch plays its
    episodes into its bag to rc 0, in a namespace of its own (e<run id>) where none is given."""
    import re

    from last_ros.data import load_trajectories

    bag = tmp_path / "bag"
    launch = subprocess.Popen(["ros2", "launch", "last_ros", "eval.launch.py", f"checkpoint:={checkpoints['last']}",
                               "levels:=['BabyAI-GoToLocal-v0']", "episodes:=1", f"bag:={bag}", "render:=false",
                               "autostart:=false"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in launch.stdout:  # the namespace it chose comes first
            lines.append(line)
            if m := re.search(r"in namespace (/e[0-9a-f]{8})\b", line):
                break
        assert m, "".join(lines)
        nodes = [f"{m.group(1)}/skill_node", f"{m.group(1)}/policy_node"]
        with ThreadPoolExecutor(2) as both:  # each ros2 call is seconds of start-up and discovery: both at once
            wait_for(lambda: list(both.map(state, nodes)) == ["unconfigured"] * 2, 120, "both model nodes, unconfigured")
            assert launch.poll() is None and not bag.exists()  # nothing plays before they are up
            for transition in ("configure", "activate"):
                for n, r in zip(nodes, both.map(lambda n: found("lifecycle", "set", n, transition), nodes)):
                    assert "Transitioning successful" in r.stdout, (n, transition, r.stdout + r.stderr)
        out, _ = launch.communicate(timeout=240)
    finally:
        if launch.poll() is None:
            launch.kill()
            launch.communicate()
    assert launch.returncode == 0, out[-3000:]
    trajs = load_trajectories(bag)
    assert len(trajs) == 1 and trajs[0].skills is not None


def test_the_readme_workspace_section_runs_in_order(tmp_path):
    """The README's "With a ROS 2 Jazzy workspace" steps failed as written: the record.launch.py step exited 1
    on the folder the step before had written (issue 39, point 5). They are docs/ros2_workspace.sh's lines,
    run here in a fresh workspace, cloned from this repository, step by step."""
    import os

    from conftest import ROOT
    from last_ros.data import load_trajectories

    script = ROOT / "docs" / "ros2_workspace.sh"
    steps = script.read_text().split("# --- the README's lines from here ---\n", 1)[1]
    assert f"```bash\n{steps}```" in (ROOT / "README.md").read_text()  # the README shows exactly these
    ws = tmp_path / "ws"
    r = subprocess.run(["bash", str(script)], env={**os.environ, "WS": str(ws), "REPO": str(ROOT)},
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert len(load_trajectories(ws / "demos" / "w0")) == 3
    (launched,) = [p for p in (ws / "demos").iterdir() if p.name != "w0"]
    assert launched.name.startswith("r") and len(load_trajectories(launched)) == 2


def test_the_nodes_log_each_step_at_debug_level(tmp_path):
    """`--log-level <node's logger>:=debug` showed nothing of the nodes' own (issue 39, point 6): the bridge
    logs each action it applies, the recorder each message it stores."""
    rec = subprocess.Popen(["ros2", "run", "last_ros", "recorder", "--ros-args", "-r", "__ns:=/dbg", "-p",
                            f"bag:={tmp_path / 'bag'}", "-p", "episodes:=1", "--log-level", "dbg.recorder:=debug"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bridge = ros2("run", "last_ros", "env_bridge", "--ros-args", "-r", "__ns:=/dbg", "-p", "driver:=expert", "-p",
                  "episodes:=1", "--log-level", "dbg.env_bridge:=debug", timeout=120)
    out, _ = rec.communicate(timeout=60)
    assert bridge.returncode == 0 and rec.returncode == 0, bridge.stderr[-2000:] + out[-2000:]
    assert "[DEBUG]" in bridge.stderr and "[dbg.env_bridge]: episode 0 step 0: applied action" in bridge.stderr
    assert "[DEBUG]" in out and "[dbg.recorder]: stored observation of episode 0, step 0" in out
