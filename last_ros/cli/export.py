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


def main(argv=None) -> int:
    from ..evaluate.config import ExportConfig
    from ..evaluate.export import run
    from ..models.checkpoint import CheckpointError
    from ..options import add_dataclass_options, dataclass_from_args

    ap = argparse.ArgumentParser(prog="last-export", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    add_dataclass_options(ap, ExportConfig)
    cfg = dataclass_from_args(ExportConfig, ap.parse_args(argv))
    try:
        cfg.check()
    except ValueError as exc:
        ap.error(str(exc))
    try:
        print(run(cfg).lines())
    except (CheckpointError, ValueError, OSError) as exc:  # OSError: a full disk
        print(f"last-export: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
