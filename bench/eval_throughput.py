"""Zero-shot evaluation in-process (`last-eval --in-process`): each level on its own, against every level in
one batch of environments (evaluate.rollout.run_levels), and where the time goes.

Method. The same checkpoints, levels and seeds (last-eval's: Table 1's five levels, `--episodes` each) are
played both ways, in turn per checkpoint so that drifting load falls on both alike: "per level" is the loop
last-eval ran before (run_in_process once per level, batch 32), "across levels" is run_levels (one batch of
32 slots that takes the next job of any level as an episode ends), and "in N processes" is what last-eval
does by default on a machine of N cores (run_shards: each checkpoint's episodes dealt out to N processes,
each running run_levels; process start and checkpoint loading included). All are greedy: every episode
must come out the same (success, steps, actions), or the run fails. Besides wall time, the agent steps and the
slot-steps spent on idle slots (a slot whose level had no seed left, stepped on a blank view) are counted
from the episodes' lengths, as the loop schedules them.

    ./last run python bench/eval_throughput.py pretrained/last.pt pretrained/bc.pt [--episodes 100] [--json F]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from last_ros.agent import Checkpoint
from last_ros.envs.levels import EVAL_LEVELS, eval_seeds
from last_ros.evaluate.rollout import run_in_process, run_levels, run_shards


def schedule(lengths: list[int], batch: int) -> tuple[int, int]:
    """(agent steps, idle slot-steps) of the loop for episodes of these lengths in this order: each slot takes
    the next episode when its own ends, every step advances all slots."""
    slots, queue, steps, busy = [0] * batch, list(lengths), 0, 0
    while queue or any(slots):
        for i in range(batch):
            if slots[i] == 0 and queue:
                slots[i] = queue.pop(0)
        steps += 1
        busy += sum(1 for s in slots if s)
        slots = [max(0, s - 1) for s in slots]
    return steps, steps * batch - busy


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2, help="processes of the third way")
    ap.add_argument("--json")
    args = ap.parse_args()
    seeds = {lv: eval_seeds(lv, args.episodes) for lv in EVAL_LEVELS}
    print(f"evaluation throughput: {len(args.checkpoints)} checkpoint(s), {args.episodes} episodes on each of "
          f"{len(EVAL_LEVELS)} levels, batch {args.batch}, {torch.get_num_threads()} torch threads")
    rows = []
    for path in args.checkpoints:
        ckpt = Checkpoint(path)
        t = time.perf_counter()
        per_level = [r for lv in EVAL_LEVELS for r in run_in_process(ckpt, lv, seeds[lv], batch=args.batch)]
        t_per_level = time.perf_counter() - t
        t = time.perf_counter()
        across = run_levels(ckpt, seeds, batch=args.batch)
        t_across = time.perf_counter() - t
        t = time.perf_counter()
        shards = run_shards([{"checkpoint": ckpt, "label": ckpt.name, "batch": args.batch}], seeds, args.workers,
                            torch.get_num_threads())
        t_shards = time.perf_counter() - t
        for other, name in ((across, "across levels"), (shards, f"{args.workers} processes")):
            same = [(a.level, a.seed, a.success, a.steps, a.actions) == (b.level, b.seed, b.success, b.steps, b.actions)
                    for a, b in zip(per_level, other)]
            if len(per_level) != len(other) or not all(same):
                raise SystemExit(f"{path}: {same.count(False)} episodes differ between per level and {name}")
        by_level = [schedule([r.steps for r in per_level if r.level == lv], args.batch) for lv in EVAL_LEVELS]
        steps_per_level, idle_per_level = map(sum, zip(*by_level))
        steps_across, idle_across = schedule([r.steps for r in across], args.batch)
        row = {"checkpoint": path, "episodes": len(across), "env_steps": sum(r.steps for r in across),
               "per_level_s": t_per_level, "across_s": t_across, "speedup": t_per_level / t_across,
               "workers": args.workers, "shards_s": t_shards, "speedup_shards": t_per_level / t_shards,
               "agent_steps_per_level": steps_per_level, "agent_steps_across": steps_across,
               "idle_share_per_level": idle_per_level / (steps_per_level * args.batch),
               "idle_share_across": idle_across / (steps_across * args.batch)}
        rows.append(row)
        print(f"{path}: {row['episodes']} episodes identical every way; per level {t_per_level:.0f} s "
              f"({steps_per_level} agent steps, {row['idle_share_per_level']:.0%} of slot-steps idle), across "
              f"levels {t_across:.0f} s ({steps_across} agent steps, {row['idle_share_across']:.0%} idle): "
              f"{row['speedup']:.2f}x; in {args.workers} processes {t_shards:.0f} s: {row['speedup_shards']:.2f}x",
              flush=True)
    base = sum(r["per_level_s"] for r in rows)
    print(f"all checkpoints: {base:.0f} s per level against {sum(r['across_s'] for r in rows):.0f} s across "
          f"levels ({base / sum(r['across_s'] for r in rows):.2f}x) and {sum(r['shards_s'] for r in rows):.0f} s in "
          f"{args.workers} processes ({base / sum(r['shards_s'] for r in rows):.2f}x)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
