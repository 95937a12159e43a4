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
import sys
import uuid

from last_ros.envs.expert import PLANNING_BUDGET
from last_ros.nodes.processes import RECORDED, NodeProcess, finish_pair, stop_after_interrupt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--namespace", default="", help="default: r<the run id's first 8 characters>, one of its own")
    ap.add_argument("--levels", default="BabyAI-GoToLocal-v0", help="comma-separated BabyAI ids")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per level")
    ap.add_argument("--seed", type=int, default=1000000, help="first seed")
    ap.add_argument("--bag", default="", help="output folder (must not exist or be empty; default: demos/<namespace>)")
    ap.add_argument("--expert-budget", type=int, default=PLANNING_BUDGET,
                    help="grid cells the bot's searches may expand per episode (its own work, not seconds)")
    ap.add_argument("--run-id", default="", help="the run's id, used by both nodes (default: a new one)")
    args = ap.parse_args()
    run_id = args.run_id or uuid.uuid4().hex[:12]
    levels = [lv.strip() for lv in args.levels.split(",") if lv.strip()]
    namespace = args.namespace or f"r{run_id[:8]}"  # NodeProcess makes it absolute, as launch_ros does
    args.bag = args.bag or f"demos/{namespace.strip('/')}"
    print(f"run {run_id} in namespace /{namespace.strip('/')}, recording to {args.bag}", flush=True)

    recorded = [0]

    def show(line):
        print(line, flush=True)
        m = RECORDED.search(line)
        if m:
            recorded[0] = int(m.group(1))

    # The recorder first: the bridge waits for its subscriber before the first episode.
    recorder = NodeProcess("recorder", namespace,
                           {"bag": args.bag, "episodes": args.episodes * len(levels), "run_id": run_id}, on_line=show)
    bridge = NodeProcess("env_bridge", namespace, {
        "driver": "expert", "levels": levels, "episodes": args.episodes, "seed": args.seed,
        "expert_budget": args.expert_budget, "run_id": run_id,
    }, on_line=show)
    try:
        return finish_pair(bridge, recorder, lambda: recorded[0])
    except KeyboardInterrupt:
        stop_after_interrupt((bridge, recorder))
        return 130


if __name__ == "__main__":
    sys.exit(main())
