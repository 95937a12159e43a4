"""last-train: step 2, temporal variational inference from recorded, segmented bags.

    last-train data/demos                                  # LAST on the rules segmentation
    last-train data/demos --method lisa --out runs/lisa    # any method: last-train --list-methods
    torchrun --nproc-per-node 2 -m last_ros.cli.train data/demos   # data-parallel (DDP)

Saves a checkpoint every epoch (and resumes from it), logs each epoch to
metrics.csv and TensorBoard, and ends with a summary and pictures. The work is
tvi/training.py's run(cfg); this parses, runs and prints.
"""

from __future__ import annotations

import argparse
import sys


def parse_args(argv=None):
    from ..tvi.config import TrainConfig, TrainRunFlags
    from ..options import add_dataclass_options

    ap = argparse.ArgumentParser(prog="last-train", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--list-methods", action="store_true", help="print every method and its flags, and exit")
    add_dataclass_options(ap, TrainConfig)
    add_dataclass_options(ap, TrainRunFlags)
    return ap, ap.parse_args(argv)


def main(argv=None) -> int:
    _, args = parse_args(argv)
    from ..models.methods import METHODS

    if args.list_methods:
        for m in METHODS.values():
            print(f"{m.name:<30} {m.to_dict()}")
        return 0
    from ..options import dataclass_from_args
    from ..tvi.config import TrainConfig, TrainRunFlags
    from ..tvi.training import TrainStopped, interrupted, run

    cfg, flags = dataclass_from_args(TrainConfig, args), dataclass_from_args(TrainRunFlags, args)
    try:
        cfg.check()
        done = run(cfg, resume=flags.resume, progress=flags.progress)
    except (TrainStopped, ValueError) as exc:  # one line, as every refusal of last-train
        print(f"last-train: {exc}", file=sys.stderr)
        return getattr(exc, "status", 2)
    except KeyboardInterrupt:
        print(f"\nlast-train: interrupted; {interrupted(cfg)}; the same command resumes", file=sys.stderr)
        return 130
    if done is not None:  # None: a DDP rank other than 0, which prints nothing
        print(done.lines())
    return 0


if __name__ == "__main__":
    sys.exit(main())
