#!/usr/bin/env python3
"""eval.launch.py for machines without ros2cli: the same nodes, the same parameters.

    ./last run python launch_scripts/eval_plain.py --checkpoint runs/demo/last/checkpoint.pt \
        --levels BabyAI-BossLevel-v0 --episodes 10 --bag runs/eval_bags/w0

Starts env_bridge (driver:=policy), skill_node (for a method with skills),
policy_node and, with --bag, a recorder as their own processes in one
namespace, and prints their output. Ends when the bridge has played its
episodes (and the recorder has them all); exits non-zero if any node failed,
a start-up error included, and then leaves no bag. Ctrl-C stops them all;
the recorder keeps the episodes completed so far. Many teams at once, and a
results table: last-eval.
"""

import argparse
import sys
import uuid
from pathlib import Path

from last_ros.nodes.processes import RECORDED, interrupted_status, stop_after_interrupt, stop_on_signals
from last_ros.envs.levels import eval_seeds
from last_ros.evaluate.graph import GraphRunError, finish_team, start_team
from last_ros.models.checkpoint import CheckpointError, load_checkpoint


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--namespace", default="", help="default: e<the run id's first 8 characters>, one of its own, so "
                    "that two teams never share node names (e0 for viewers/foxglove_eval_layout.json)")
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--levels", default="BabyAI-BossLevel-v0", help="comma-separated BabyAI ids")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per level")
    ap.add_argument("--seed", type=int, default=-1, help="first seed of every level (default: its evaluation seeds)")
    ap.add_argument("--bag", type=Path, help="record the episodes into this folder (new or empty)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sample", action="store_true", help="sample skills and actions instead of the most likely")
    ap.add_argument("--max-steps", type=int, default=0)
    ap.add_argument("--action-timeout", type=float, default=30.0)
    ap.add_argument("--run-id", default="", help="the run's id, used by every node of the team (default: a new one)")
    ap.add_argument("--no-render", dest="render", action="store_false",
                    help="no frames on <namespace>/image (faster, smaller bags)")
    args = ap.parse_args()
    stop_on_signals()  # SIGTERM and SIGHUP end it as Ctrl-C does: the nodes stopped, the bag closed
    levels = [lv.strip() for lv in args.levels.split(",") if lv.strip()]
    try:
        skills = load_checkpoint(args.checkpoint)["method"]["skills"]
    except CheckpointError as exc:
        print(f"eval_plain: {exc}", file=sys.stderr)
        return 2
    recorded = [0]

    def show(node, line):
        print(line, flush=True)
        m = RECORDED.search(line) if node == "recorder" else None
        if m:
            recorded[0] = int(m.group(1))

    firsts = [args.seed if args.seed >= 0 else eval_seeds(lv, args.episodes).start for lv in levels]
    run_id = args.run_id or uuid.uuid4().hex[:12]
    namespace = args.namespace or f"e{run_id[:8]}"
    print(f"run {run_id} in namespace /{namespace.strip('/')}", flush=True)
    team = start_team(namespace, args.checkpoint, skills, levels, firsts, args.episodes, args.bag,
                      max_steps=args.max_steps, greedy=not args.sample, device=args.device,
                      action_timeout_s=args.action_timeout, on_line=show, run_id=run_id, render=args.render)
    try:
        return finish_team(team, lambda: recorded[0])
    except GraphRunError as exc:
        print(f"eval_plain: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        stop_after_interrupt(team.values())
        return interrupted_status()


if __name__ == "__main__":
    sys.exit(main())
