"""last-record: expert demonstrations through the real nodes into MCAP bags.

For each worker, an env_bridge (driver:=expert) and a recorder run as their
own processes in namespace /r<run>/w<i> (a run of its own, so that runs sharing a
ROS graph never mix; the recorder keeps only its bridge's run id); worker i takes seeds start+i, start+i+W, ...
of every level, so workers never share a seed and a skipped seed is replaced
by the worker's next one. The same mechanism spreads over machines on one ROS
graph. Ends with a summary read back from the bags themselves.

The same command on the same --out resumes a stopped recording; more --episodes
or more --levels top it up (each level's next seeds, a new level from
--seed-start, in a bag folder of the sitting's own): the result is what one
run of the larger command records.
"""

from __future__ import annotations

import argparse
import sys

from ..envs.levels import EVAL_LEVELS, EXCLUDED_LEVELS, TRAIN_LEVELS
from ..nodes.config import DEMO_EPISODES, DEMO_LEVELS, DEMO_WORKERS, RecordConfig
from ..nodes.recording import RecordStopped, run
from ..options import RunFlags, add_dataclass_options, dataclass_from_args


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="last-record", description=__doc__.split("\n\n")[0])
    add_dataclass_options(ap, RecordConfig)
    ap.add_argument("--list-levels", action="store_true", help="print the default training set and exit")
    ap.add_argument("--demo", action="store_true",
                    help=f"last-demo's recording: {', '.join(DEMO_LEVELS)}, {DEMO_EPISODES} each, {DEMO_WORKERS} "
                         "worker, into runs/demo/bags")
    add_dataclass_options(ap, RunFlags)
    args = ap.parse_args(argv)
    if args.demo:
        given = argv if argv is not None else sys.argv
        args.levels = args.levels or list(DEMO_LEVELS)
        args.episodes = DEMO_EPISODES if "--episodes" not in given else args.episodes
        args.workers = DEMO_WORKERS if "--workers" not in given else args.workers
        args.out = "runs/demo/bags" if "--out" not in given else args.out
    return ap, args


def list_levels() -> None:
    print("\n".join(TRAIN_LEVELS))
    print(f"# {len(TRAIN_LEVELS)} training levels; held out for evaluation: {', '.join(EVAL_LEVELS)}; "
          f"excluded: " + "; ".join(f"{k} ({v})" for k, v in EXCLUDED_LEVELS.items()), file=sys.stderr)


def main(argv=None) -> int:
    ap, args = parse_args(argv)
    if args.list_levels:
        list_levels()
        return 0
    from ..envs.babyai import UnknownLevelError

    cfg = dataclass_from_args(RecordConfig, args)
    try:
        cfg.check()
    except (UnknownLevelError, ValueError) as exc:
        ap.error(str(exc))
    if held_out := cfg.held_out():
        print(f"last-record: warning: {', '.join(held_out)} {'is' if len(held_out) == 1 else 'are'} held out for "
              "zero-shot evaluation; demonstrations of it in training data leak the test tasks", file=sys.stderr)
    try:
        done = run(cfg, progress=args.progress)
    except RecordStopped as exc:
        print(f"last-record: {exc}", file=sys.stderr)
        return exc.status
    print(done.lines())
    if done.warning():
        print(f"last-record: {done.warning()}", file=sys.stderr)
    return done.status


if __name__ == "__main__":
    sys.exit(main())
