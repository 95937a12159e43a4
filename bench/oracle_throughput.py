"""The bot's cost where it plans most: the look-ahead oracle (evaluate/oracle.py) and the demonstrator
(envs.expert.demonstrate), with minigrid's BabyAIBot against envs.bot.Bot, its rewrite.

Method. The same episodes are played with each bot in turn (minigrid's first, then ours, episode by
episode, so that drifting load falls on both alike): oracle episodes of a checkpoint on `--levels`
(last-eval's seeds), and bot demonstrations of training seeds. Every episode must come out the same
(actions, skills, and the oracle's count of decisions and how each was settled), or the run fails. The
baseline is minigrid's class put in Bot's place for the whole run of its episodes.

    ./last run python bench/oracle_throughput.py runs/v37/lambda1/checkpoint.pt [--episodes 3] [--first-episode 1] [--json F]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import asdict

import torch
from minigrid.utils.baby_ai_bot import BabyAIBot

import last_ros.envs.bot as bot_module
from last_ros.agent import Checkpoint
from last_ros.envs.expert import demonstrate
from last_ros.envs.levels import TRAIN_SEED_START, eval_seeds
from last_ros.evaluate.oracle import Oracle

OURS = bot_module.Bot


def timed(bot_class, fn):
    bot_module.Bot = bot_class  # where the oracle and the demonstrator look their bot up, at each call
    try:
        t = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t
    finally:
        bot_module.Bot = OURS


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--levels", default="BabyAI-BossLevel-v0,BabyAI-SynthSeq-v0,BabyAI-MiniBossLevel-v0")
    ap.add_argument("--episodes", type=int, default=3, help="oracle episodes per level")
    ap.add_argument("--first-episode", type=int, default=1,
                    help="of last-eval's seeds (BossLevel's episode 0 fails, 2,880 steps: an hour for both bots)")
    ap.add_argument("--demos", type=int, default=20, help="bot demonstrations per level")
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    oracle = Oracle(Checkpoint(args.checkpoint), args.horizon)
    rows = []
    for level in args.levels.split(","):
        for kind, seeds in (("oracle", eval_seeds(level, args.episodes, args.first_episode)),
                            ("demonstrate", range(TRAIN_SEED_START, TRAIN_SEED_START + args.demos))):
            spent = {"minigrid": 0.0, "ours": 0.0}
            steps = 0
            for seed in seeds:
                if kind == "oracle":
                    run = lambda: asdict(oracle.episode(level, seed))  # noqa: E731
                else:
                    run = lambda: [a for a in demonstrate(level, seed)[1]]  # noqa: E731
                theirs, t_theirs = timed(BabyAIBot, run)
                ours, t_ours = timed(OURS, run)
                if theirs != ours:
                    raise SystemExit(f"{kind} {level} seed {seed}: the two bots played different episodes")
                spent["minigrid"] += t_theirs
                spent["ours"] += t_ours
                steps += ours["steps"] if kind == "oracle" else len(ours)
            rows.append({"kind": kind, "level": level, "episodes": len(seeds), "steps": steps, **spent,
                         "speedup": spent["minigrid"] / spent["ours"]})
            r = rows[-1]
            print(f"{kind:<11} {level:<26} {r['episodes']:>3} episodes ({steps} steps) identical: minigrid's bot "
                  f"{r['minigrid']:.1f} s, ours {r['ours']:.1f} s: {r['speedup']:.2f}x", flush=True)
    for kind in ("oracle", "demonstrate"):
        mine = [r for r in rows if r["kind"] == kind]
        total = sum(r["minigrid"] for r in mine) / sum(r["ours"] for r in mine)
        print(f"{kind}: {total:.2f}x over all its episodes (median of levels "
              f"{statistics.median(r['speedup'] for r in mine):.2f}x)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
