#!/usr/bin/env python3
"""record.launch.py for machines without ros2cli: the same two nodes, the same parameters.

    ./last run python launch_scripts/record_plain.py --levels BabyAI-GoTo-v0 --episodes 5

Starts env_bridge (driver:=expert) and recorder as their own processes in one
namespace and prints their output. The bridge exits after its episodes, the
recorder after all of them (levels x episodes). Ctrl-C stops both; the
recorder closes its bag, keeping the episodes completed so far. Exits nonzero
if either node failed. Many workers at once: last-record.
"""

import argparse
import os
import subprocess
import sys
import time

from last_ros.cli.procs import NodeProcess


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--namespace", default="w0")
    ap.add_argument("--levels", default="BabyAI-GoToLocal-v0", help="comma-separated BabyAI ids")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per level")
    ap.add_argument("--seed", type=int, default=1000000, help="first seed")
    ap.add_argument("--bag", default="demos/w0", help="output folder (must not exist or be empty)")
    ap.add_argument("--expert-budget", type=float, default=5.0, help="bot compute seconds per episode")
    args = ap.parse_args()
    levels = [lv.strip() for lv in args.levels.split(",") if lv.strip()]
    namespace = args.namespace  # NodeProcess makes it absolute, as launch_ros does

    def show(line):
        print(line, flush=True)

    # The recorder first: the bridge waits for its subscriber before the first episode.
    recorder = NodeProcess("recorder", namespace,
                           {"bag": args.bag, "episodes": args.episodes * len(levels)}, on_line=show)
    bridge = NodeProcess("env_bridge", namespace, {
        "driver": "expert", "levels": levels, "episodes": args.episodes, "seed": args.seed,
        "expert_budget_s": args.expert_budget,
    }, on_line=show)
    nodes = (bridge, recorder)
    complete = True
    try:
        # A failed recorder (e.g. a bad bag folder) would leave the bridge waiting for it.
        while bridge.poll() is None:
            if recorder.poll():
                bridge.stop()
            time.sleep(0.1)
        bridge.wait()
        if bridge.proc.returncode != 0:
            recorder.stop()  # no more episodes are coming
        try:
            recorder.wait(30)  # it takes the last episodes, then stops by itself
        except subprocess.TimeoutExpired:
            print(f"{recorder.name} did not get all episodes; stopping it", file=sys.stderr)
            recorder.stop()
            complete = False
    except KeyboardInterrupt:
        # A Ctrl-C typed in the terminal reached the nodes too (one process group), and a second
        # SIGINT would cut the recorder's bag close short: then forward it only to a node that
        # has not exited after a few seconds.
        deadline = time.monotonic() + (5 if typed_in_terminal() else 0)
        while time.monotonic() < deadline and any(n.poll() is None for n in nodes):
            time.sleep(0.05)
        for node in nodes:
            node.stop()  # SIGINT if still running, SIGKILL after 10 s
        return 130
    failed = [f"{n.name} exited with status {n.proc.returncode}" for n in nodes if n.proc.returncode]
    for line in failed:
        print(line, file=sys.stderr)
    return 0 if complete and not failed else 1


def typed_in_terminal() -> bool:
    """Whether we run in the foreground of a terminal, where Ctrl-C signals the whole process group."""
    try:
        with open("/dev/tty") as tty:
            return os.tcgetpgrp(tty.fileno()) == os.getpgrp()
    except OSError:
        return False


if __name__ == "__main__":
    sys.exit(main())
