"""last-experiment: the paper's Table 1 experiment, from nothing to a RESULTS.md.

    last-experiment                                  # the default size, on this machine (hours)
    last-experiment --results docs/RESULTS.md        # the same, updating the repository's report
    last-experiment --size paper --device cuda       # the paper's model size on a GPU
    last-experiment --quick                          # a smoke run (minutes), all of it in a temp folder
    last-experiment ... --status                     # where a run stands: done, running, to do

The report goes to <root>/RESULTS.md unless --results names another file.

Stages, each cached under --root (a folder named by a hash of the settings
it depends on), so the run resumes where it stopped and a changed setting
reruns only what it affects:

1. record    the training set through env_bridge + recorder (last-record), a
             chunk of levels at a time
2. segment   the initial segmentation (rules; the bot's subgoals too for
             last-expert-subgoals)
3. train     every method (LAST and BC with --seeds training seeds, the rest
             --other-seeds), LAST at each lambda of the study and with each
             --compressions term, keeping the --snapshots epochs; --jobs at once
4. validate  every snapshot on the validation levels (training levels,
             held-out evaluation seeds): each method's training length and
             LAST's compression term and lambda are chosen here, never on the
             evaluation levels
5. evaluate  the chosen snapshots zero-shot on the five evaluation levels
6. rl        with --rl-tasks: online RL of LAST's and the baselines' chosen
             checkpoints on downstream tasks, --rl-seeds each (last-rl)
7. report    RESULTS.md: Table 1 with intervals over seeds and episodes, the
             paired difference LAST - BC, the ablations, the validation
             choices, the lambda study, the skill libraries, the command,
             commit and wall time; the RL curves; pictures beside it
"""

from __future__ import annotations

import argparse
import sys

from ..experiment.driver import run
from ..experiment.config import ExperimentConfig
from ..options import add_dataclass_options, dataclass_from_args


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="last-experiment", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    add_dataclass_options(ap, ExperimentConfig)
    return ap, ap.parse_args(argv)


def main(argv=None) -> int:
    from ..nodes.processes import stop_on_signals

    stop_on_signals()  # SIGTERM and SIGHUP end it as Ctrl-C does: its jobs are stopped too, from here on
    argv = sys.argv[1:] if argv is None else list(argv)
    ap, args = parse_args(argv)
    cfg = dataclass_from_args(ExperimentConfig, args).resolved()
    try:
        cfg.check()
    except ValueError as exc:
        ap.error(str(exc))
    try:
        run(cfg, argv)
    except (RuntimeError, ValueError) as exc:
        print(f"last-experiment: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:  # the jobs it was running, stopped
        stopped = ", ".join(map(str, exc.args))
        print(f"last-experiment: interrupted{': stopped ' + stopped if stopped else ''}; the same command resumes "
              "(finished jobs are kept)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
