"""How long each node takes to start and to stop: the time from its process starting to its first log line
(ready: parameters read, checkpoint and sentence encoder loaded, publishers and subscriptions made), and
from a SIGINT to the process having exited, with its exit status.

Method. Each node is started N times as its own process (a new domain, localhost discovery, nothing else on
the graph), in turn with the others (A B C D E, then again), so load drifts over all of them alike. The
baseline is a bare rclpy node in the same loop: `rclpy.init`, one node, one log line, spin; its times are the
floor any node pays (the interpreter, rclpy, DDS). A node that exits non-zero, or that has not exited 10 s
after the SIGINT (then killed), fails the benchmark. `--load K` runs K busy processes beside it, the loaded
machine on which launch's SIGINT -> SIGTERM (5 s) -> SIGKILL escalation used to bite.

`--tree PATH` runs another checkout's nodes (PYTHONPATH=PATH) with this environment, so an old commit can be
measured beside the new one (`git worktree add /tmp/old <commit>`).

    ./last run python bench/node_lifecycle.py --checkpoint runs/demo/last/checkpoint.pt [--runs 20] [--load 2]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time

BASELINE = """
import rclpy, signal
from rclpy.node import Node
rclpy.init()
stop = []
signal.signal(signal.SIGINT, lambda *a: stop.append(1))
node = Node("bare_node")
node.get_logger().info("ready")
while not stop:
    rclpy.spin_once(node, timeout_sec=0.1)
node.destroy_node()
rclpy.shutdown()
"""


def node_command(name: str) -> list[str]:
    return [sys.executable, "-c", f"from last_ros.nodes.{name} import main; main()"]


def commands(checkpoint: str, bags: str) -> dict[str, list[str]]:
    return {
        "bare rclpy node": [sys.executable, "-c", BASELINE],
        "env_bridge": node_command("env_bridge") + ["--ros-args", "-p", "driver:=policy", "-p", "episodes:=0"],
        "recorder": node_command("recorder") + ["--ros-args", "-p", f"bag:={bags}/bag"],
        "skill_node": node_command("skill_node") + ["--ros-args", "-p", f"checkpoint:={checkpoint}"],
        "policy_node": node_command("policy_node") + ["--ros-args", "-p", f"checkpoint:={checkpoint}"],
    }


def once(cmd: list[str], env: dict, cwd: str) -> tuple[float, float, int]:
    """(seconds to the first log line, seconds from SIGINT to exit, exit status)."""
    t0 = time.monotonic()
    # Not run in a checkout: `python -c` puts the working folder first on sys.path.
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True, cwd=cwd)
    for line in p.stdout:
        if "[INFO]" in line or "[WARN]" in line:
            break
    else:
        raise SystemExit(f"{cmd[-1]}: exited before logging, status {p.wait()}")
    ready = time.monotonic()
    p.send_signal(signal.SIGINT)
    try:
        p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        raise SystemExit(f"{' '.join(cmd[2:4])}: still running 10 s after SIGINT") from None
    return ready - t0, time.monotonic() - ready, p.returncode


def busy():
    while True:
        pass


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a last-train checkpoint.pt (a method with skills)")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--load", type=int, default=0, help="busy processes beside the nodes")
    ap.add_argument("--tree", help="the checkout whose last_ros to run (default: this one)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    env = dict(os.environ, ROS_DOMAIN_ID=str(60 + os.getpid() % 40), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    if args.tree:
        env["PYTHONPATH"] = os.path.abspath(args.tree) + os.pathsep + env.get("PYTHONPATH", "")
    hogs = [multiprocessing.Process(target=busy, daemon=True) for _ in range(args.load)]
    for h in hogs:
        h.start()
    figures: dict[str, dict[str, list]] = {}
    try:
        with tempfile.TemporaryDirectory() as bags:
            where = subprocess.run([sys.executable, "-c", "import last_ros; print(last_ros.__file__)"], env=env,
                                   cwd=bags, capture_output=True, text=True, check=True).stdout.strip()
            print(f"last_ros from {where}", flush=True)
            cmds = commands(os.path.abspath(args.checkpoint), bags)
            for r in range(args.runs):
                for name, cmd in cmds.items():
                    start, stop, status = once(cmd, env, bags)
                    if status != 0:
                        raise SystemExit(f"{name}: exit status {status} after SIGINT (run {r})")
                    f = figures.setdefault(name, {"start": [], "exit": []})
                    f["start"].append(start)
                    f["exit"].append(stop)
                print(f"run {r + 1}/{args.runs}: " + ", ".join(
                    f"{n} {f['start'][-1]:.2f}/{f['exit'][-1]:.2f}" for n, f in figures.items()), flush=True)
    finally:
        for h in hogs:
            h.kill()
    print(f"\n{args.runs} runs per node, load {args.load}, tree {args.tree or '.'}; seconds")
    print(f"{'node':<16} {'start p50':>9} {'start max':>9} {'exit p50':>9} {'exit max':>9}")
    for name, f in figures.items():
        print(f"{name:<16} {statistics.median(f['start']):>9.2f} {max(f['start']):>9.2f} "
              f"{statistics.median(f['exit']):>9.2f} {max(f['exit']):>9.2f}")
    if args.json:
        with open(args.json, "w") as out:
            json.dump({"runs": args.runs, "load": args.load, "tree": args.tree, "figures": figures}, out, indent=1)


if __name__ == "__main__":
    main()
