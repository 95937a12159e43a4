"""Online RL throughput: environment steps per second of last-rl's loop, in-process, and where they go.

Method. One offline checkpoint, one task, the loop's own pieces (evaluate.rollout.run_episodes for
collection through agent.Agent with pi_psi in p's place, rl.sac for replay and updates), timed by phase
over `--iterations` iterations after one warm-up iteration:

  collect   `--envs` episodes at once, capped at `--max-steps`: environment, pi_psi's step and pi's
            step (pi's share is timed around agent.low.step, which is what a frozen pi costs)
  update    `updates_per_step` gradient steps per collected step, each on `--batch` replayed episodes

The figure is collected environment steps over the wall time of collection and updates; each phase's
share is given beside it. Repeats are medians.

Then, with `--loop-steps N` (0 skips it), the whole of last-rl's loop (rl.loop.train_rl) in-process and
over the graph (`--graph`: `--workers` node teams of env_bridge, skill_node, policy_node and recorder in
their own processes, the learner here), alternately, `--loop-repeats` times each, on the same budget. Its
figure is environment steps per second between the first held-out evaluation and the end of the budget
(the evaluations themselves are left out: both run them in-process), and the ratio graph / in-process of
runs next to each other.

    ./last run python bench/rl_throughput.py --checkpoint runs/last/checkpoint.pt [--level BabyAI-SynthLoc-v0]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--level", default="BabyAI-SynthLoc-v0")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=256)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--updates-per-step", type=float, default=0.02)
    ap.add_argument("--iterations", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--loop-steps", type=int, default=3000, help="budget of each whole-loop run (0: skip them)")
    ap.add_argument("--loop-repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2, help="--graph: node teams side by side")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    from last_ros.agent import Checkpoint
    from last_ros.envs.levels import rl_seeds
    from last_ros.evaluate.rollout import run_episodes
    from last_ros.rl.sac import HighLevelSAC, Replay, collate_episodes, episode_record

    torch.set_num_threads(args.threads)
    ckpt = Checkpoint(args.checkpoint)
    ckpt.goals.warm()
    sac = HighLevelSAC(ckpt.models["p"], ckpt.kept)
    replay = Replay(100_000)
    rows = []
    for it in range(args.iterations + 1):
        agent = ckpt.agent(args.envs, greedy=False, p=sac.actor)
        pi_time = [0.0]
        step = agent.low.step

        def timed(*a, **k):
            t = time.perf_counter()
            out = step(*a, **k)
            pi_time[0] += time.perf_counter() - t
            return out

        agent.low.step = timed
        t0 = time.perf_counter()
        results = run_episodes(agent, args.level, rl_seeds(args.level, it * args.envs, args.envs), "bench",
                               args.max_steps, trace=True)
        t1 = time.perf_counter()
        for r in results:
            replay.add(episode_record(r, ckpt.goals(r.mission)))
        steps = sum(r.steps for r in results)
        n_updates = max(1, round(steps * args.updates_per_step))
        for _ in range(n_updates):
            sac.update(collate_episodes(replay.sample(args.batch, sac.generator), ckpt.config.K, "cpu"))
        t2 = time.perf_counter()
        if it == 0:
            continue  # warm-up
        rows.append({"steps": steps, "collect_s": t1 - t0, "update_s": t2 - t1, "pi_s": pi_time[0],
                     "updates": n_updates, "steps_per_s": steps / (t2 - t0)})
        print(f"iteration {it}: {steps} steps, collection {t1 - t0:.1f} s (pi {pi_time[0]:.1f} s), "
              f"{n_updates} updates {t2 - t1:.1f} s: {steps / (t2 - t0):.0f} steps/s")
    med = lambda k: statistics.median(r[k] for r in rows)  # noqa: E731
    total = med("collect_s") + med("update_s")
    summary = {"steps_per_s": med("steps_per_s"), "collect_steps_per_s": med("steps") / med("collect_s"),
               "share_collect": med("collect_s") / total, "share_update": med("update_s") / total,
               "share_pi": med("pi_s") / total, "rows": rows}
    print(f"\nsummary: {summary['steps_per_s']:.0f} environment steps/s of online training ({args.level}, "
          f"{args.envs} envs, {args.updates_per_step:g} updates per step of {args.batch} episodes); collection "
          f"{summary['collect_steps_per_s']:.0f} steps/s alone. Time: collection {summary['share_collect']:.0%} "
          f"(the frozen pi {summary['share_pi']:.0%}), updates {summary['share_update']:.0%}")
    if args.loop_steps:
        summary["loop"] = loops(args)
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))
    return 0


def loops(args) -> dict:
    """last-rl's whole loop in-process and over the graph, alternately, on the same budget."""
    import tempfile

    from last_ros.rl.loop import RLConfig, train_rl

    rows = []
    for rep in range(args.loop_repeats):
        pair = {}
        for graph in (False, True):
            with tempfile.TemporaryDirectory() as out:
                cfg = RLConfig(checkpoint=str(args.checkpoint), level=args.level, out=out, steps=args.loop_steps,
                               envs=args.envs, max_steps=args.max_steps, batch=args.batch,
                               updates_per_step=args.updates_per_step, eval_every=10 * args.loop_steps,
                               eval_episodes=1, graph=graph, workers=args.workers, seed=rep)
                timeline = train_rl(cfg, log=lambda m: None)["timeline"]
            evals = [t for t, kind, _ in timeline if kind == "eval"]
            updates = [(t, steps) for t, kind, steps in timeline if kind == "update"]
            if len(updates) < 2:
                raise SystemExit(f"--loop-steps {args.loop_steps}: {len(updates)} round(s) of updates, too few to "
                                 "time a steady rate; give a larger budget")
            # whole: from the end of the first evaluation to the last update (collection and updates, the
            # graph's process start included); steady: from the first update on, start-up left out
            key = "graph" if graph else "in_process"
            pair[key] = updates[-1][1] / (updates[-1][0] - evals[0])
            pair[key + "_steady"] = (updates[-1][1] - updates[0][1]) / (updates[-1][0] - updates[0][0])
            pair[key + "_first_batch_s"] = updates[0][0] - evals[0]
        pair["ratio"] = pair["graph"] / pair["in_process"]
        pair["ratio_steady"] = pair["graph_steady"] / pair["in_process_steady"]
        rows.append(pair)
        print(f"loop {rep}: in-process {pair['in_process']:.0f} steps/s (steady {pair['in_process_steady']:.0f}, "
              f"first batch after {pair['in_process_first_batch_s']:.1f} s), graph ({args.workers} teams) "
              f"{pair['graph']:.0f} steps/s (steady {pair['graph_steady']:.0f}, first batch after "
              f"{pair['graph_first_batch_s']:.1f} s), ratio {pair['ratio']:.2f} (steady {pair['ratio_steady']:.2f})")
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    print(f"loop summary: median in-process {med['in_process']:.0f}, graph {med['graph']:.0f} steps/s, ratio "
          f"{med['ratio']:.2f} ({min(r['ratio'] for r in rows):.2f}-{max(r['ratio'] for r in rows):.2f}); steady "
          f"{med['in_process_steady']:.0f} and {med['graph_steady']:.0f} steps/s, ratio {med['ratio_steady']:.2f}")
    return {**med, "rows": rows}


if __name__ == "__main__":
    raise SystemExit(main())
