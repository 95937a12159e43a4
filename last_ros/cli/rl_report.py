"""last-rl-report: last-rl runs side by side, a method per name and a run (a seed) per folder.

    last-rl-report flat=runs/rl/MiniBoss/flat-s0,runs/rl/MiniBoss/flat-s1 last='runs/rl/MiniBoss/last-s*' \\
        --target 47 --out runs/rl/MiniBoss/report

Each method's held-out success (greedy, every evaluation of every seed); its start and its end of the
budget, with a 95% t-interval over the seeds; the change from start to end paired on the same held-out
episodes (every evaluation of a run plays its level's same evaluation seeds), a bootstrap over the seeds and
their episodes; and the steps each seed needs to reach --target (sample efficiency, the paper's Sec. 4.5
claim). Written to --out: report.md, the same tables, and curves.png, the bands over the seeds. A run is
read from its curve.csv, which carries every evaluation with the outcome of each held-out episode: the file
copied alone to a folder (a results folder, another machine) stands for its run.
"""

from __future__ import annotations

import argparse
import sys

from ..options import add_dataclass_options, dataclass_from_args
from ..rl.config import ReportConfig
from ..rl.report import run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="last-rl-report", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    add_dataclass_options(ap, ReportConfig)
    try:
        print(run(dataclass_from_args(ReportConfig, ap.parse_args(argv))).lines())
    except ValueError as exc:
        print(f"last-rl-report: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
