"""last-export: a trained checkpoint as weights only, to act with and to share.

Drops what only a resumed training reads (the optimiser, the random state) and the lists of training
episodes: a LAST checkpoint of 24 MB becomes about 10 MB. The result loads wherever a checkpoint is
taken (last-eval, last-rl --checkpoint, the nodes' checkpoint parameter) and acts exactly as the
original; last-train refuses to resume from it. The names of its skills (stored at training) go with
it; a checkpoint trained before they were is named from --demos, the demonstrations it trained on.

    last-export runs/train/last pretrained/last.pt
    last-export runs/train/last pretrained/last.pt --demos data/demos      # an older checkpoint, named
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    from ..models.checkpoint import CheckpointError, checkpoint_file, load_checkpoint, save_checkpoint, weights_only

    ap = argparse.ArgumentParser(prog="last-export", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("checkpoint", type=Path, help="a checkpoint.pt, or a last-train / last-rl output folder")
    ap.add_argument("out", type=Path, help="the weights-only file to write (never overwritten)")
    ap.add_argument("--demos", nargs="*", type=Path, default=[],
                    help="the demonstrations it trained on: names its skills where the checkpoint holds none")
    args = ap.parse_args(argv)
    if args.out.exists():
        ap.error(f"{args.out} exists; never overwritten")
    from ..evaluate.library import LABELS, with_labels

    try:
        state = load_checkpoint(args.checkpoint)
        if args.demos:
            state = with_labels(state, args.checkpoint, args.demos)
    except (CheckpointError, ValueError) as exc:
        print(f"last-export: {exc}", file=sys.stderr)
        return 2
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        save_checkpoint(args.out, weights_only(state))
    except OSError as exc:
        print(f"last-export: {exc}", file=sys.stderr)
        return 2
    source = checkpoint_file(args.checkpoint)
    print(f"exported   {source} ({source.stat().st_size / 2**20:.1f} MiB) -> {args.out} "
          f"({args.out.stat().st_size / 2**20:.1f} MiB, weights only), epoch {state.get('epoch')}")
    if state.get("kept_skills"):
        names = state.get(LABELS, {})
        print("skills     " + ("; ".join(f"{k}: {v}" for k, v in names.items()) if names else
                               "not named (trained before names were stored): give --demos to name them"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
