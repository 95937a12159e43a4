"""last-demo: the pipeline on a small default, end to end through the nodes.

1. record expert demonstrations through env_bridge and recorder (last-record)
2. segment them with the offline rules (last-segment)
3. train LAST on them (last-train; resumes, so a finished run only reports)
   (evaluation through the nodes and RL join as they land)

Each stage reuses what an earlier run left in --out, so a second run is quick;
delete the folder to start over.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..envs.levels import TRAIN_SEED_START
from .record import DEMO_LEVELS


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="last-demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/demo"))
    ap.add_argument("--levels", default=",".join(DEMO_LEVELS))
    ap.add_argument("--episodes", type=int, default=20, help="demonstrations per level")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--epochs", type=int, default=20, help="training epochs")
    args = ap.parse_args(argv)
    levels = [lv for lv in args.levels.split(",") if lv]
    bags = args.out / "bags"

    print(f"== 1. demonstrations ({len(levels)} levels x {args.episodes}) ==")
    if bags.exists() and any(bags.rglob("*.mcap")):
        from .record import summary

        print(f"reusing the recording in {bags} (delete it to record anew)")
        print(summary(bags, 0.0, []).split("\nspeed")[0])
    else:
        from .record import record

        status = record(levels, args.episodes, args.workers, bags, TRAIN_SEED_START, 5.0)
        if status:
            return status

    print("\n== 2. initial segmentation (rules) ==")
    from . import segment

    status = segment.main([str(bags)])
    if status:
        return status
    from ..data import load_trajectories
    from ..plots import plot_segments, segment_rows

    trajs = load_trajectories(bags, segmentation="rules")
    shown = [next(t for t in trajs if t.provenance.level == lv) for lv in levels
             if any(t.provenance.level == lv for t in trajs)]
    png = plot_segments([segment_rows(t, f"{t.provenance.level[7:-3]}: {t.goal}") for t in shown],
                        args.out / "segmentation.png", "initial segmentation (rules): one demonstration per level")

    print(f"\n== 3. temporal variational inference (LAST, {args.epochs} epochs) ==")
    from . import train

    status = train.main([str(bags), "--out", str(args.out / "last"), "--epochs", str(args.epochs), "--K", "20",
                         "--batch-size", "8"])
    if status:
        return status

    print("\n== summary ==")
    print(f"{'stage':<24} {'output'}")
    print(f"{'demonstrations':<24} {bags}/ ({len(trajs)} episodes, {sum(map(len, trajs))} steps)")
    print(f"{'segmentation (rules)':<24} {bags}/*/segmentation/rules.jsonl, picture {png}")
    print(f"{'LAST':<24} {args.out / 'last' / 'checkpoint.pt'}, pictures {args.out / 'last'}/*.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
