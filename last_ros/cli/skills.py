"""last-skills: is a skill library worth steering? Two measures of a checkpoint's kept skills, and a gallery.

    last-skills runs/last --demos runs/val_demos                        # steerability and the gallery (a minute)
    last-skills runs/last --demos runs/val_demos --oracle --baseline runs/bc
                                                                        # and the look-ahead oracle on Table 1's levels

Steerability: from q's segment starts in held-out demonstrations (record them
on validation levels with seeds no training run used, e.g. `last-record
--levels ... --seed-start 1900000`, then `last-segment`), each kept skill is
forced for H steps with pi, and the first subgoal event the simulator shows
is counted: does the choice of skill change what happens? The oracle: zero-
shot success when a look-ahead over every kept skill, judged by the bot's
current subgoal, chooses the skills (pi executes as usual), beside p's own
choices and the baseline's on the same episodes. Writes, into --out:
steer.md, steer.json, skill_events.png, gallery/index.html (GIFs in
gallery/gifs/), and with --oracle, oracle/ (table.md, paired.md, oracle.json,
episodes.jsonl, success.png).
"""

from __future__ import annotations

import argparse
import sys

from ..evaluate.config import SkillsConfig
from ..options import RunFlags, add_dataclass_options, dataclass_from_args


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="last-skills", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    add_dataclass_options(ap, SkillsConfig)
    add_dataclass_options(ap, RunFlags)
    return ap, ap.parse_args(argv)


def main(argv=None) -> int:
    ap, parsed = parse_args(argv)
    cfg = dataclass_from_args(SkillsConfig, parsed)
    try:
        cfg.check()
    except ValueError as exc:
        ap.error(str(exc))
    from ..evaluate.skills import run
    from ..models.checkpoint import CheckpointError

    try:
        result = run(cfg, progress=dataclass_from_args(RunFlags, parsed).progress)
    except (CheckpointError, ValueError) as exc:
        print(f"last-skills: {exc}", file=sys.stderr)
        return 2
    print(result.lines())
    return 0


if __name__ == "__main__":
    sys.exit(main())
