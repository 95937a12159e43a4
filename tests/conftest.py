"""Test isolation: a ROS graph of our own, the shared data, and helpers that wait on conditions.

Each test run gets its own ROS_DOMAIN_ID and localhost-only discovery, set
here before anything imports rclpy, so concurrent runs never see each other.

Tiers (pytest.ini's markers): `ros` for tests that start nodes or record bags
through them, `slow` for minutes-long ones; `./last test --fast` runs the rest.
A test that uses the node recording (`recorded`, `bag_copy`) is `ros` by that
alone; the fast tier trains and segments on `demo_bag`, the same bot's
demonstrations written without ROS (tests/synthetic.py).
"""

import contextlib
import os
import random
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

# Under pytest-xdist (-n N) the workers share the run's id: one random base, one domain per worker (gw0, gw1...).
_run = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid() ^ time.time_ns())
_worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:])
os.environ["ROS_DOMAIN_ID"] = str((random.Random(_run).randint(1, 101) + _worker - 1) % 101 + 1)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# A suite started in the background (`cmd &` in a script, nohup) inherits SIGINT ignored, and so would every
# process it starts: Ctrl-C tests would then test nothing. Handled here, it is default again in the children.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
# What the run makes in $TMPDIR for itself (set here, not by the caller; xdist's workers inherit the controller's):
# removed when the run passes, kept to read when it fails (pytest_sessionfinish)
_SCRATCH = [k for k in ("ROS_LOG_DIR", "LAST_ROS_SENTENCE_CACHE") if k not in os.environ]
os.environ.setdefault("ROS_LOG_DIR", str(Path(os.environ.get("TMPDIR", "/tmp")) / f"last_ros_test_logs_{os.getpid()}"))
# One sentence-embedding cache for the run and every process it starts: a trainer, evaluator or learner whose
# strings are all in it never loads the encoder (seconds each); test_a_real_sentence_embedding loads it.
os.environ.setdefault("LAST_ROS_SENTENCE_CACHE",
                      str(Path(os.environ.get("TMPDIR", "/tmp")) / f"last_ros_test_sentences_{os.getpid()}.npz"))

# One torch thread in this process and every one it starts, unless the caller chose: tests run a learner here
# beside node processes, and OpenMP threads that outnumber the cores spin-wait (a 4 s RL test took 86 s
# beside two busy processes on 2 cores). Tests of the thread count itself set it for their processes.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from synthetic import LEVELS, SEED, write_bag  # noqa: E402  (after the environment above)

ROOT = Path(__file__).resolve().parents[1]
NEEDS_ROS = {"recorded", "bag_copy"}  # fixtures that record through the nodes


def pytest_sessionfinish(session, exitstatus):
    if exitstatus == 0:
        for key in _SCRATCH:
            path = Path(os.environ[key])
            shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)


def pytest_collection_modifyitems(items):
    for item in items:
        if NEEDS_ROS & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.ros)
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # The minutes-long tests first, then those that start nodes (seconds to half a minute each), and the
        # in-process ones last, to fill the end: no worker starts a long one while the other runs out of work.
        # The order is a function of the collection alone, as pytest-xdist needs it to be the same in each worker
        items.sort(key=lambda item: (item.get_closest_marker("slow") is None, item.get_closest_marker("ros") is None))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """A test outside the ros tier, its fixtures and the processes it starts may start no node (the fast tier's
    promise, kept by nodes.processes.executable instead of by hand)."""
    from last_ros.nodes.processes import OUTSIDE_ROS_TIER

    if item.get_closest_marker("ros") is None:
        os.environ[OUTSIDE_ROS_TIER] = item.nodeid
    try:
        yield
    finally:
        os.environ.pop(OUTSIDE_ROS_TIER, None)


def wait_for(condition, timeout: float, what, interval: float = 0.02, team: dict | None = None):
    """Poll `condition` until it is truthy; fail the test naming `what` (a string, or a function that says
    where things stood at the failure) after `timeout` s. With a `team` (name -> NodeProcess) a member that
    exits first fails it at once, and either failure shows each member's last lines: a timeout on a loaded
    CI machine must say where the graph stood."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        dead = [p for p in (team or {}).values() if p.poll() is not None]
        if dead:
            raise AssertionError(f"{dead[0].name} exited with status {dead[0].poll()} while waiting for "
                                 f"{what() if callable(what) else what}" + team_tail(team))
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what() if callable(what) else what}"
                         + team_tail(team or {}))


def team_tail(team: dict, lines: int = 6) -> str:
    """Each member's last output lines, for a failure message."""
    return "".join(f"\n--- {name}:\n" + "\n".join(p.lines[-lines:]) for name, p in team.items())


@contextlib.contextmanager
def spinning(namespace: str, name: str = "test_driver"):
    """An rclpy node of the test's own, spun in a thread (it may add publishers and subscriptions as it goes)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    node = rclpy.create_node(name, namespace=namespace)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    stop = threading.Event()
    spinner = threading.Thread(target=lambda: [executor.spin_once(0.05) for _ in iter(stop.is_set, True)])
    spinner.start()
    try:
        yield node
    finally:
        stop.set()
        spinner.join()
        node.destroy_node()
        rclpy.shutdown()


def exits(proc, timeout: float, when: str, context=()) -> int:
    """A node process's exit status; one still running after `timeout` s fails the test with its output
    (stopped first: a recorder's closing lines say which episodes it still waits for)."""
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.stop()
        raise AssertionError(f"{proc.name} still running {timeout:.0f} s {when}:\n"
                             + "\n".join([*context, *proc.lines])) from None


def record_pair(bag: Path, levels=LEVELS, episodes=3, namespace="/t", seed=SEED, timeout=90, **bridge_params):
    """Run env_bridge (expert) and recorder as their own processes until the bag is closed."""
    from last_ros.nodes.processes import NodeProcess

    rec = NodeProcess("recorder", namespace, {"bag": str(bag), "episodes": episodes * len(levels)})
    bridge = NodeProcess("env_bridge", namespace, {"driver": "expert", "levels": list(levels),
                                                   "episodes": episodes, "seed": seed, **bridge_params})
    try:
        assert bridge.wait(timeout) == 0, "\n".join(bridge.lines)
        assert exits(rec, timeout, "after the bridge finished", bridge.lines) == 0, "\n".join(rec.lines)
    finally:
        bridge.stop()
        rec.stop()
    return bridge, rec


@pytest.fixture(scope="session")
def recorded(tmp_path_factory):
    """One real recording through env_bridge and recorder, shared by the read-only tests: 3 episodes on each
    of two levels."""
    bag = tmp_path_factory.mktemp("recorded") / "bag"
    bridge, rec = record_pair(bag)
    return bag, bridge, rec


@pytest.fixture(scope="session")
def demo_bag(tmp_path_factory):
    """The same demonstrations as `recorded` (levels, seeds, episodes), written without ROS."""
    return write_bag(tmp_path_factory.mktemp("demos") / "bag")


@pytest.fixture
def demo_copy(demo_bag, tmp_path):
    """A private copy of `demo_bag`, to write beside or damage."""
    dst = tmp_path / "bag"
    shutil.copytree(demo_bag, dst)
    return dst


@pytest.fixture(scope="session")
def demos(demo_bag):
    """`demo_bag`'s trajectories."""
    from last_ros.data import load_trajectories

    return load_trajectories(demo_bag)


@pytest.fixture(scope="session")
def segmented(demo_bag, tmp_path_factory):
    """`demo_bag` with its rules and expert segmentations stored beside it."""
    bag = tmp_path_factory.mktemp("segmented") / "bag"
    shutil.copytree(demo_bag, bag)
    return segment(bag)


def segment(bag: Path, backends=("rules", "expert")) -> Path:
    """Store these segmentations beside a bag folder's one bag file, as last-segment does."""
    from last_ros.data import find_bags, load_trajectories
    from last_ros.segment import Segmenter
    from last_ros.segment.store import Writer

    (mcap,) = find_bags(bag)
    for backend in backends:
        seg = Segmenter(backend)
        w = Writer(mcap, backend, seg.settings)
        for traj, result in seg.segment_all(load_trajectories(bag)):
            w.add(traj, result)
        w.close()
    return bag


@pytest.fixture
def bag_copy(recorded, tmp_path):
    """A private copy of the shared recording, to damage."""
    dst = tmp_path / "bag"
    shutil.copytree(recorded[0], dst)
    return dst


def cli(command: str, *argv, env: dict | None = None, check: bool = False) -> subprocess.CompletedProcess:
    """A console script (`last-train`, ...) run as `main(argv)` in this process, its exit status and output
    as subprocess.run gives them: the same code without a new interpreter importing torch (2-3 s a call).
    `env` is set for the call; `check`: a non-zero status fails the test with its stderr. The tests of a script's own process (its entry point, a kill, a signal)
    start it as a process. Signal handlers and torch's thread count are put back after."""
    import contextlib
    import importlib
    import io
    import os
    import signal

    import torch

    main = importlib.import_module("last_ros.cli." + command.removeprefix("last-").replace("-", "_")).main
    out, err = io.StringIO(), io.StringIO()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    threads, saved = torch.get_num_threads(), {k: os.environ.get(k) for k in env or {}}
    os.environ.update(env or {})
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in argv])
            except SystemExit as exc:  # argparse's errors, and sys.exit()
                code = exc.code if isinstance(exc.code, int) or exc.code is None else (print(exc.code) or 1)
    finally:
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        torch.set_num_threads(threads)
    assert not (check and code), f"{command} exited with {code}:\n{err.getvalue()[-2000:]}"
    return subprocess.CompletedProcess([command, *argv], code or 0, out.getvalue(), err.getvalue())


def run_node(node: str, *ros_args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    from last_ros.nodes.processes import executable

    return subprocess.run([str(executable(node)), "--ros-args", *ros_args], capture_output=True, text=True,
                          timeout=timeout)


SMALL_MODEL = dict(d_modality=16, d_model=32, n_layers=1, n_heads=2, d_cell=4)
EVAL_LEVEL = "BabyAI-GoToLocal-v0"  # a level of the shared recording, short episodes (64 steps at most)


@pytest.fixture(scope="session")
def checkpoints(segmented, tmp_path_factory):
    """A small LAST and a small BC trained on `segmented`: {"last": path, "bc": path}."""
    from last_ros.tvi.config import TrainConfig
    from last_ros.tvi.train import train

    out = tmp_path_factory.mktemp("checkpoints")
    paths = {}
    for method in ("last", "bc"):
        cfg = TrainConfig(bags=[str(segmented)], out=str(out / method), method=method, K=8, model=SMALL_MODEL,
                          epochs=25, lr=3e-3, batch_size=6, val_fraction=0.0, warmup=0.5)
        paths[method] = Path(train(cfg, progress=False, log=lambda *_: None)["checkpoint"])
    return paths


def foxglove_reads(mcap: Path, layout: Path) -> None:
    """viewers/check_bag.mjs on a bag and its layout: Foxglove's own MCAP, .msg and CDR readers decode every
    message, every frame is one an Image panel draws, and every topic and field the layout names has a
    message. Skipped, saying why, where Node.js or the readers (`npm ci --prefix viewers`, which ./last test
    runs) are missing."""
    import shutil
    import warnings

    if shutil.which("node") is None or not (ROOT / "viewers" / "node_modules").is_dir():
        warnings.warn(f"{mcap}: not read with Foxglove's readers (no Node.js, or no viewers/node_modules: "
                      "npm ci --prefix viewers)")
        return
    r = subprocess.run(["node", str(ROOT / "viewers" / "check_bag.mjs"), str(mcap), "--layout", str(layout)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]


def assert_replays(traj, max_steps=None):
    """Re-run a recorded episode in the simulator from its level, seed and actions: every recorded
    observation must come back (the bag holds what was executed, and only that)."""
    import numpy as np

    from last_ros.envs import Episode

    env = Episode(traj.provenance.level, max_steps)
    view = env.reset(traj.provenance.seed)
    for t, action in enumerate(traj.actions.tolist()):
        assert np.array_equal(view.image, traj.images[t]) and view.direction == traj.directions[t], \
            f"{traj.provenance}: step {t} differs from the simulator's"
        view = env.step(action)
    assert np.array_equal(view.image, traj.final_image), f"{traj.provenance}: final observation differs"
    assert view.terminated == traj.terminated and (view.reward > 0) == traj.success
    env.close()


def recorded_counter():
    """(count, on_line): the recorder's count of recorded episodes, kept up from its output lines."""
    from last_ros.nodes.processes import RECORDED

    got = [0]

    def on_line(node, line):
        m = RECORDED.search(line) if node == "recorder" else None
        if m:
            got[0] = int(m.group(1))
    return got, on_line


def play_team(namespace, checkpoint, skills, level, first_seed, episodes, bag, **options):
    """A closed loop of real node processes (evaluate.graph.start_team) through its episodes; returns the
    team (its processes ended) and the recorded trajectories, by seed."""
    from last_ros.data import load_trajectories
    from last_ros.evaluate.graph import finish_team, start_team

    got, on_line = recorded_counter()
    team = start_team(namespace, checkpoint, skills, [level], [first_seed], episodes, bag, on_line=on_line, **options)
    try:
        assert finish_team(team, lambda: got[0]) == 0, team_tail(team, 12)
    finally:
        for p in team.values():
            p.stop()
    return team, sorted(load_trajectories(bag), key=lambda t: t.provenance.seed)
