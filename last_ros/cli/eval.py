"""last-eval: step 3, zero-shot success of trained checkpoints on levels they never trained on.

    last-eval runs/last runs/bc                                # through the live nodes, 100 episodes per level
    last-eval runs/last runs/bc --in-process --episodes 30     # batched in one process (the same episodes)
    last-eval runs/last --levels BabyAI-GoTo-v0 --workers 2    # any levels; node triplets side by side
    last-eval runs/last --in-process --skills p,fixed,random,shuffled --levels BabyAI-GoTo-v0
                                                               # do p's skill ids carry information?
    last-eval runs/last runs/rl/checkpoint.pt --in-process --levels BabyAI-GoTo-v0 --episodes 1000 --first-episode 200
                                                               # did RL help? unused episodes, paired with the start

Each level draws its seeds from its own block of the evaluation range (below
the demonstrations' seeds; envs/levels.py). Writes, into --out: table.md and
table.csv (the shape of the paper's Table 1, its rows beside ours, success
with 95% intervals), episodes.jsonl (level, seed, success, steps, skills used,
switches), success.png, and per checkpoint an episode's skills beside its
frames (episode_<name>.png) and the skill transition matrix
(transitions_<name>.png); through the nodes, the bags too. With two or more
checkpoints, paired.md: each against the first on the same episodes.
"""

from __future__ import annotations

import argparse
import sys

from ..evaluate.config import EvalConfig
from ..options import RunFlags, add_dataclass_options, dataclass_from_args


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="last-eval", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    add_dataclass_options(ap, EvalConfig)
    add_dataclass_options(ap, RunFlags)
    return ap, ap.parse_args(argv)


def main(argv=None) -> int:
    from ..envs.babyai import UnknownLevelError
    from ..nodes.processes import stop_on_signals

    stop_on_signals()  # SIGTERM and SIGHUP end it as Ctrl-C does, its nodes stopped, from here on
    ap, parsed = parse_args(argv)
    cfg = dataclass_from_args(EvalConfig, parsed)
    try:
        cfg.check()
    except (UnknownLevelError, ValueError) as exc:
        ap.error(str(exc))
    return run(cfg, progress=dataclass_from_args(RunFlags, parsed).progress)


def run(cfg: EvalConfig, progress: bool = True) -> int:
    """last-eval after parsing (its settings checked): evaluate.zero_shot.run, its tables printed; the exit
    status, an error said in one line."""
    from ..evaluate.zero_shot import EvalStopped, run as evaluate

    try:
        result = evaluate(cfg, progress=progress)
    except EvalStopped as exc:
        print(f"last-eval: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:  # the nodes are stopped and the bags closed by then (evaluate.graph)
        from ..nodes.processes import interrupted_status

        print(f"last-eval: interrupted; no table was written (the bags of the episodes played are in "
              f"{cfg.out / 'bags'})", file=sys.stderr)
        return interrupted_status()
    print(result.lines())
    if result.warning():
        print(f"last-eval: {result.warning()}", file=sys.stderr)
    return result.status


if __name__ == "__main__":
    sys.exit(main())
