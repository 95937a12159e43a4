"""Online RL throughput: environment steps per second of last-rl's loop, in-process, and where they go.

Method. One offline checkpoint, one task, the loop's own pieces (evaluate.rollout.run_episodes for
collection through agent.Agent with pi_psi in p's place, rl.sac for replay and updates), timed by phase
over `--iterations` iterations after one warm-up iteration:

  collect   each configuration's episodes at once (its ENVS), capped at `--max-steps`: environment,
            pi_psi's step and pi's step (pi's share is timed around agent.low.step, which is what a
            frozen pi costs); with `minigrid`, the environments make their observations with minigrid's
            own gen_obs instead of envs.babyai.agent_view (as the loop did before agent_view)
  update    for each of `--configs` (TUNE:UPDATES_PER_STEP:BATCH[:ENVS[:MORE...]], e.g.
            all:0.02:8:8:minigrid, the first loop: whole padded episodes, every weight, minigrid's
            observations; heads:0.25:256:16, single transitions on the frozen trunk's stored state;
            all:0.25:8:16:window16:span32, spans of 32 steps of episodes with the history a 16-step
            attention window lets reach them, last-rl's --window and --update-span), its gradient steps per
            collected step on its own replay of its own episodes; storing them (the trunk pass of --tune
            heads) counts as its update time

With `--method flat` (a BC checkpoint), the learner is last-rl's flat SAC from scratch over actions.

Each configuration's figure is collected environment steps over the wall time of collection and its
updates, in the same iterations (interleaved, so the machine's load hits all alike); the ratio to the
first configuration is given beside it. Repeats are medians.

Then, with `--loop-steps N` (0 skips it), the whole of last-rl's loop (rl.loop.train_rl, at the last of
`--configs`) in-process and over the graph (`--graph`: `--workers` node teams of env_bridge, skill_node,
policy_node and recorder in their own processes, the learner here; paced to the learner, last-rl's
default, and unpaced, `--no-pace`, as it was before), alternately, `--loop-repeats` times each, on the
same budget. Its figure is environment steps per second (of the episodes learned from) between the first held-out
evaluation and the end of the budget (the evaluations themselves are left out: both run them
in-process), and the ratio graph / in-process of runs next to each other.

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
    ap.add_argument("--envs", type=int, default=8, help="episodes at once where a configuration gives no ENVS")
    ap.add_argument("--max-steps", type=int, default=256)
    ap.add_argument("--configs", default="all:0.02:8:8:minigrid,heads:0.25:256:8,heads:0.25:256:16,heads:1:256:16",
                    help="TUNE:UPDATES_PER_STEP:BATCH[:ENVS[:MORE...]] (MORE: minigrid, windowN, spanN), "
                         "comma-separated; the first is the baseline of the ratios")
    ap.add_argument("--method", default="hierarchical", choices=("hierarchical", "flat"),
                    help="hierarchical: pi_psi over the checkpoint's skills; flat: SAC over actions from scratch "
                         "(a BC checkpoint)")
    ap.add_argument("--iterations", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--loop-steps", type=int, default=3000, help="budget of each whole-loop run (0: skip them)")
    ap.add_argument("--loop-repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2, help="--graph: node teams side by side")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    from last_ros.agent import Agent, Checkpoint
    from last_ros.envs import Episode
    from last_ros.envs.levels import rl_seeds
    from last_ros.evaluate.rollout import run_episodes
    from last_ros.rl import HighLevelSAC, episode_record
    from last_ros.rl.loop import RLConfig, _policy_and_prior

    torch.set_num_threads(args.threads)
    configs, names, learners, ckpts = [], [], [], {}
    for c in args.configs.split(","):
        tune, ratio, batch, *rest = c.split(":")
        more = rest[1:]
        window = next((int(m[6:]) for m in more if m.startswith("window")), 0)
        span = next((int(m[4:]) for m in more if m.startswith("span")), 0)
        configs.append((tune, float(ratio), int(batch), int(rest[0]) if rest else args.envs, "minigrid" in more))
        names.append(c)
        if window not in ckpts:
            ckpts[window] = Checkpoint(args.checkpoint, window=window or None)
        cfg = RLConfig(checkpoint=str(args.checkpoint), method=args.method, tune=tune, update_span=span, window=window)
        start, kept, prior = _policy_and_prior(cfg, ckpts[window])
        learners.append((HighLevelSAC(start, kept, cfg, prior=prior, tune=tune), ckpts[window]))
    next(iter(ckpts.values())).goals.warm()
    replays = [sac.new_replay(100_000) for sac, _ in learners]

    def minigrid_episode(level):  # minigrid's own observations: the instance's agent_view hook removed
        episode = Episode(level, args.max_steps)
        del episode.env.unwrapped.gen_obs
        return episode

    rows = []
    for it in range(args.iterations + 1):
        row = {}
        for name, (tune, ratio, batch, envs, minigrid), (sac, ckpt), replay in zip(names, configs, learners, replays):
            agent = Agent(ckpt, envs, False, sac.actor, primitive=args.method == "flat")
            pi_time = [0.0]
            step = agent.low.step

            def timed(*a, _step=step, **k):
                t = time.perf_counter()
                out = _step(*a, **k)
                pi_time[0] += time.perf_counter() - t
                return out

            agent.low.step = timed
            t0 = time.perf_counter()
            # each configuration its own seeds, the same in every run
            results = run_episodes(agent, [(args.level, s) for s in rl_seeds(args.level, it * 64, envs)], "bench",
                                   max_steps=args.max_steps, trace=True, make_env=minigrid_episode if minigrid else None)
            collect = time.perf_counter() - t0
            records = [episode_record(r, ckpt.goals(r.mission)) for r in results]
            steps = sum(r.steps for r in results)
            t1 = time.perf_counter()
            sac.remember(replay, records)
            n_updates = max(1, round(steps * ratio))
            for _ in range(n_updates):
                sac.update(sac.sample(replay, batch, "cpu"))
            row[name] = {"steps": steps, "collect_s": collect, "pi_s": pi_time[0],
                         "update_s": time.perf_counter() - t1, "updates": n_updates}
        if it == 0:
            continue  # warm-up
        rows.append(row)
        print(f"iteration {it}: " + "; ".join(
            f"{name} {v['steps']} steps, collection {v['collect_s']:.1f} s (pi {v['pi_s']:.1f} s), {v['updates']} "
            f"updates {v['update_s']:.1f} s" for name, v in row.items()), flush=True)
    med = lambda f: statistics.median(f(r) for r in rows)  # noqa: E731
    summary = {"configs": {}, "rows": rows}
    print(f"\nsummary ({args.level}, {args.threads} threads)")
    base = None
    for name in names:
        rate = med(lambda r: r[name]["steps"] / (r[name]["collect_s"] + r[name]["update_s"]))
        collect = med(lambda r: r[name]["steps"] / r[name]["collect_s"])
        pi_share = med(lambda r: r[name]["pi_s"] / r[name]["collect_s"])
        per_update = med(lambda r: r[name]["update_s"] / r[name]["updates"])
        share = med(lambda r: r[name]["update_s"] / (r[name]["collect_s"] + r[name]["update_s"]))
        ratios = [r[name]["steps"] / (r[name]["collect_s"] + r[name]["update_s"]) for r in rows]
        base = base or ratios
        rel = statistics.median(a / b for a, b in zip(ratios, base))
        summary["configs"][name] = {"steps_per_s": rate, "collect_steps_per_s": collect, "share_pi_of_collection":
                                    pi_share, "seconds_per_update": per_update, "share_update": share,
                                    "ratio_to_first": rel}
        print(f"  {name:26s} {rate:6.0f} environment steps/s ({rel:.2f}x the first); collection alone {collect:.0f} "
              f"steps/s (pi {pi_share:.0%} of it); {per_update * 1000:.1f} ms per update, updates {share:.0%} of "
              f"the time")
    if args.loop_steps and args.method == "flat":
        print("the whole-loop runs are hierarchical (over the graph: skill nodes); skipped with --method flat")
    elif args.loop_steps:
        summary["loop"] = loops(args, configs[-1])
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))
    return 0


def loops(args, config) -> dict:
    """last-rl's whole loop in-process, over the graph paced and over the graph unpaced, alternately, on the
    same budget."""
    import tempfile

    from last_ros.rl.loop import RLConfig, train_rl

    rows = []
    for rep in range(args.loop_repeats):
        pair = {}
        for key in ("in_process", "graph", "graph_unpaced"):
            graph = key != "in_process"
            with tempfile.TemporaryDirectory() as out:
                tune, ratio, batch, envs, _ = config
                cfg = RLConfig(checkpoint=str(args.checkpoint), level=args.level, out=out, steps=args.loop_steps,
                               envs=envs, max_steps=args.max_steps, tune=tune, batch=batch, batch_episodes=batch,
                               updates_per_step=ratio, eval_every=10 * args.loop_steps,
                               eval_episodes=1, graph=graph, workers=args.workers, seed=rep,
                               pace=key != "graph_unpaced")
                timeline = train_rl(cfg, log=lambda m: None)["timeline"]
            evals = [t for t, kind, _ in timeline if kind == "eval"]
            updates = [(t, steps) for t, kind, steps in timeline if kind == "update"]
            if len(updates) < 2:
                raise SystemExit(f"--loop-steps {args.loop_steps}: {len(updates)} round(s) of updates, too few to "
                                 "time a steady rate; give a larger budget")
            # whole: from the end of the first evaluation to the last update (collection and updates, the
            # graph's process start included); steady: from the first update on, start-up left out
            pair[key] = updates[-1][1] / (updates[-1][0] - evals[0])
            pair[key + "_steady"] = (updates[-1][1] - updates[0][1]) / (updates[-1][0] - updates[0][0])
            pair[key + "_first_batch_s"] = updates[0][0] - evals[0]
        for key in ("graph", "graph_unpaced"):
            pair[f"ratio_{key}"] = pair[key] / pair["in_process"]
            pair[f"ratio_{key}_steady"] = pair[f"{key}_steady"] / pair["in_process_steady"]
        rows.append(pair)
        print(f"loop {rep}: in-process {pair['in_process']:.0f} steps/s (steady {pair['in_process_steady']:.0f}, "
              f"first batch after {pair['in_process_first_batch_s']:.1f} s); graph ({args.workers} teams) paced "
              f"{pair['graph']:.0f} steps/s (steady {pair['graph_steady']:.0f}, first batch after "
              f"{pair['graph_first_batch_s']:.1f} s), ratio {pair['ratio_graph']:.2f} (steady "
              f"{pair['ratio_graph_steady']:.2f}); unpaced {pair['graph_unpaced']:.0f} steps/s (steady "
              f"{pair['graph_unpaced_steady']:.0f}), ratio {pair['ratio_graph_unpaced']:.2f} (steady "
              f"{pair['ratio_graph_unpaced_steady']:.2f})", flush=True)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    print(f"loop summary (medians): in-process {med['in_process']:.0f} steps/s (steady "
          f"{med['in_process_steady']:.0f}); graph paced {med['graph']:.0f} (steady {med['graph_steady']:.0f}), "
          f"ratio {med['ratio_graph']:.2f} (steady {med['ratio_graph_steady']:.2f}); graph unpaced "
          f"{med['graph_unpaced']:.0f} (steady {med['graph_unpaced_steady']:.0f}), ratio "
          f"{med['ratio_graph_unpaced']:.2f} (steady {med['ratio_graph_unpaced_steady']:.2f})")
    return {**med, "rows": rows}


if __name__ == "__main__":
    raise SystemExit(main())
