#!/usr/bin/env python3
"""The bot's planning work per episode, per level: what `--expert-budget`'s default rests on.

    ./last run python bench/expert_work.py --seeds 60            # every training and evaluation level
    ./last run python bench/expert_work.py --levels BabyAI-GoTo-v0 --seeds 200

For each level and seed, runs the BabyAI bot to the end of the episode with
no budget and counts the grid cells its searches expand (the unit of
envs.expert's budget); a seed still planning after --hang-s seconds counts
as a hang. Prints the largest work of a finished episode per level, the
overall maximum beside the default budget, and every hang with the work it
had done by then (a hang passes the budget within seconds).
"""

import argparse
import signal
import sys
import time

from last_ros.envs import EVAL_LEVELS, PLANNING_BUDGET, TRAIN_LEVELS, Episode, check_level


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang()


def work(level: str, seeds, hang_s: float):
    from minigrid.utils.baby_ai_bot import BabyAIBot

    episode, rows = Episode(level), []
    signal.signal(signal.SIGALRM, _alarm)
    for seed in seeds:
        step, bot, t0 = episode.reset(seed), None, time.perf_counter()
        signal.setitimer(signal.ITIMER_REAL, hang_s)
        try:
            bot = BabyAIBot(episode.env)
            while not step.done:
                step = episode.step(bot.replan())
            outcome = "done"
        except _Hang:
            outcome = "hang"
        except Exception as exc:  # the bot's own assertions
            outcome = type(exc).__name__
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        rows.append((seed, outcome, bot.bfs_step_counter if bot else 0, time.perf_counter() - t0))
    episode.close()
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", help="comma-separated BabyAI ids (default: the training and evaluation levels)")
    ap.add_argument("--seeds", type=int, default=60, help="seeds per level from --seed-start (default 60)")
    ap.add_argument("--seed-start", type=int, default=1_000_000)
    ap.add_argument("--hang-s", type=float, default=5.0, help="seconds after which a seed counts as a hang")
    args = ap.parse_args(argv)
    levels = [check_level(lv.strip()) for lv in args.levels.split(",")] if args.levels else \
        list(TRAIN_LEVELS + EVAL_LEVELS)
    most, hangs, n = (0, "", 0), [], 0
    print(f"{'level':<36} {'seeds':>5} {'done':>5} {'max cells':>10} {'max s':>6}")
    for lv in levels:
        rows = work(lv, range(args.seed_start, args.seed_start + args.seeds), args.hang_s)
        done = [r for r in rows if r[1] == "done"]
        top = max(done, key=lambda r: r[2], default=(0, "", 0, 0.0))
        print(f"{lv:<36} {len(rows):>5} {len(done):>5} {top[2]:>10,} {top[3]:>6.2f}", flush=True)
        most = max(most, (top[2], f"{lv} seed {top[0]}", 0))
        hangs += [(lv, r) for r in rows if r[1] == "hang"]
        n += len(done)
    print(f"\nfinished episodes: {n}; most work: {most[0]:,} cells ({most[1]}); default budget "
          f"{PLANNING_BUDGET:,} cells ({PLANNING_BUDGET / max(most[0], 1):.1f} times that)")
    for lv, (seed, _, cells, secs) in hangs:
        print(f"hang: {lv} seed {seed}: {cells:,} cells in {secs:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
