"""last-rl: step 4, online hierarchical RL of the high-level policy on a downstream task (paper Sec. 4.5).

    last-rl --checkpoint runs/last/checkpoint.pt --level BabyAI-BossLevel-v0 --steps 50000 --out runs/rl/boss

pi stays frozen; pi_psi, started from the checkpoint's p, learns by SAC to choose skills and when to end
them, kept near p by the KL terms. Progress, a held-out evaluation every --eval-every steps, curves
(curve.csv, train.csv, TensorBoard) and a resumable state; the result, --out/checkpoint.pt, is a checkpoint that skill_node runs as it is.
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    from ..nodes.processes import stop_on_signals
    from ..options import RunFlags, add_dataclass_options, dataclass_from_args

    stop_on_signals()  # SIGTERM and SIGHUP end it as Ctrl-C does, its nodes stopped, from here on

    from ..rl.config import RLConfig
    from ..rl.loop import RLStopped, interrupted, run

    ap = argparse.ArgumentParser(prog="last-rl", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    add_dataclass_options(ap, RLConfig)
    add_dataclass_options(ap, RunFlags)  # how this sitting shows itself, not what it learns (compared on resume)
    args = ap.parse_args(argv)
    cfg = dataclass_from_args(RLConfig, args)
    from ..envs.babyai import UnknownLevelError

    try:
        cfg.check()
    except (UnknownLevelError, ValueError) as exc:
        ap.error(str(exc))
    try:
        done = run(cfg, progress=dataclass_from_args(RunFlags, args).progress)
    except RLStopped as exc:
        print(f"last-rl: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:  # its nodes, if any, are stopped by then
        print(f"\nlast-rl: interrupted; {interrupted(cfg)}; the same command resumes from it", file=sys.stderr)
        return 130
    print(done.lines())
    return 0


if __name__ == "__main__":
    sys.exit(main())
