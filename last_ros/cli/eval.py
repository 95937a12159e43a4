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
import time
from pathlib import Path

from ..evaluate.config import EvalConfig
from ..options import RunFlags, add_dataclass_options, dataclass_from_args
from ..progress import Progress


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


def run(args: EvalConfig, progress: bool = True) -> int:
    """last-eval after parsing (its settings checked): load every checkpoint, evaluate, write the tables and
    pictures; the exit status, an error said in one line. last-demo's evaluation calls it."""
    from ..agent import Checkpoint
    from ..envs.babyai import check_levels
    from ..envs.levels import eval_seeds
    from ..models.checkpoint import CheckpointError, checkpoint_file

    levels, probes = check_levels(args.levels), args.probes
    seeds = {lv: eval_seeds(lv, args.episodes, args.first_episode) for lv in levels}
    import torch

    torch.set_num_threads(max(1, args.threads))
    paths = [checkpoint_file(c) for c in args.checkpoints]
    try:  # every checkpoint up front: a bad one is an error before anything runs
        ckpts = [Checkpoint(p, args.device, args.window or None) for p in paths]
    except CheckpointError as exc:
        print(f"last-eval: {exc}", file=sys.stderr)
        return 2
    labels = args.label_names or _labels(ckpts)
    try:
        return evaluate(ckpts, labels, levels, seeds, args, probes, progress=progress)
    except KeyboardInterrupt:  # the nodes are stopped and the bags closed by then (evaluate.graph)
        from ..nodes.processes import interrupted_status

        print(f"last-eval: interrupted; no table was written (the bags of the episodes played are in "
              f"{args.out / 'bags'})", file=sys.stderr)
        return interrupted_status()


def _videos(results, labels, args: EvalConfig, names=None) -> list[Path]:
    """args.videos episodes per level and row, the lowest seeds (chosen by seed, never by outcome), into
    --out/videos/<row>/, each skill captioned with its name (`names`: row -> the checkpoint's). Through the
    nodes each is replayed from its bag and checked step by step against the recorded observations;
    in-process, from its actions."""
    from ..data import load_trajectories
    from ..evaluate.report import file_name
    from ..evaluate.video import episode_frames, fit, result_episode, video_name, write_video

    bags = {} if args.in_process else {
        (label, t.provenance.level, t.provenance.seed): t for label in labels
        for t in load_trajectories(args.out / "bags" / file_name(label))}
    chosen = {}
    for r in sorted(results, key=lambda r: r.seed):
        mine = chosen.setdefault((r.method, r.level), [])
        if len(mine) < args.videos:
            mine.append(r)
    written = []
    for (method, _), rs in chosen.items():
        for r in rs:
            key = (method, r.level, r.seed)
            traj = bags[key] if key in bags else result_episode(r)
            frames, fps, _ = fit(episode_frames(traj, (names or {}).get(method), max_steps=args.max_steps or None),
                                 4.0, 60.0)  # <= ~1 min
            written.append(write_video(frames, args.out / "videos" / file_name(method) /
                                       video_name(traj, episode_id=False), fps))
    return written


def _labels(ckpts) -> list[str]:
    """The method's name, and its folder's where two checkpoints share a method."""
    names = [c.name for c in ckpts]
    return [n if names.count(n) == 1 else f"{n} ({c.path.parent.name})" for n, c in zip(names, ckpts)]


def probe_runs(ckpt, label: str, probes: list[str]) -> list[tuple[str, str]]:
    """(skills, label) per row: "fixed" becomes one row per kept skill; a method without skills gets its one
    row, since there is nothing to probe."""
    if probes == ["p"]:
        return [("p", label)]
    if not ckpt.method.skills:
        return [("p", f"{label} [no skills]")]
    kept = ckpt.kept or range(ckpt.models["p"].cfg.K)
    return [(f"fixed:{k}", f"{label} [fixed {k}]") if x == "fixed" else (x, f"{label} [{x}]")
            for x in probes for k in (kept if x == "fixed" else [None])]


def evaluate(ckpts, labels, levels, seeds, args: EvalConfig, probes=("p",), progress: bool = True) -> int:
    from ..evaluate.graph import GraphRunError, run_on_graph
    from ..evaluate.report import file_name, plain_table, write_report
    from ..evaluate.rollout import in_process_workers, run_shards

    runs = {label: probe_runs(ckpt, label, list(probes)) for ckpt, label in zip(ckpts, labels)}
    total = sum(len(r) for r in runs.values()) * len(levels) * args.episodes
    workers = in_process_workers(args.workers, total) if args.in_process else (args.workers or 1)
    mode = (f"in-process ({workers} process{'es' if workers > 1 else ''})" if args.in_process
            else f"through the nodes ({workers} worker(s))")
    bar = Progress(total, "evaluating", "ep", progress)
    results, t0, steps, graph, shards = [], time.perf_counter(), 0, [], []
    for ckpt, label in zip(ckpts, labels):
        kept = f"{len(ckpt.kept)} kept skills" if ckpt.kept else ("all skills" if ckpt.method.skills else "no skills")
        bar.write(f"{label}: {ckpt.path} ({kept}), {mode}")
        if args.in_process:  # every level in one batch of environments (rollout.run_levels), in `workers` shards
            shards += [dict(checkpoint=ckpt, window=args.window or None, label=row,
                            max_steps=args.max_steps or None, batch=args.batch, greedy=not args.sample,
                            skills=skills, min_steps=args.min_skill_steps) for skills, row in runs[label]]
        else:  # one after another on the same model nodes, each checkpoint swapped in through their lifecycle
            graph.append((ckpt.path, label, ckpt.method.skills, args.out / "bags" / file_name(label)))
    if shards:
        results += run_shards(shards, {lv: seeds[lv] for lv in levels}, workers, args.threads,
                              on_results=lambda played: bar.update(len(played)))
    if graph:
        try:
            for played in run_on_graph(graph, {lv: seeds[lv].start for lv in levels}, args.episodes,
                                       workers=workers, max_steps=args.max_steps, greedy=not args.sample,
                                       device=args.device, action_timeout_s=args.action_timeout, say=bar.write,
                                       on_episode=lambda w: bar.update(1), namespace=args.namespace,
                                       render=args.render, window=args.window):
                results += played
        except GraphRunError as exc:
            bar.close()
            print(f"last-eval: {exc}", file=sys.stderr)
            return 1
    bar.close()
    wall = time.perf_counter() - t0
    steps = sum(r.steps for r in results)
    missing = total - len(results)
    cap = f"episodes capped at {args.max_steps} steps" if args.max_steps else "each level's own step limit"
    first = f", from its episode {args.first_episode}" if args.first_episode else ""
    lasting = f", each skill held at least {args.min_skill_steps} steps" if args.min_skill_steps > 1 else ""
    note = (f"{'Sampled' if args.sample else 'Greedy'}, {mode}, {cap}{lasting}; seeds: each level's own evaluation "
            f"block{first} (envs/levels.py eval_seeds).")
    report = write_report(results, levels, args.out, note, args.max_steps or None)
    if args.videos:
        from ..evaluate.video import ReplayMismatch

        try:
            names = {row: ckpt.labels for ckpt, label in zip(ckpts, labels) for _, row in runs[label]}
            report["paths"] += _videos(results, labels, args, names)
        except ReplayMismatch as exc:  # a bag that does not hold what the simulator does
            print(f"last-eval: {exc}", file=sys.stderr)
            return 1
    print(plain_table(report["rows"], levels))
    if list(probes) != ["p"]:  # do the skill ids carry information? each probe against p's own choices
        from ..evaluate.results import probe_table

        table = probe_table([r.row() for r in results], levels)
        (args.out / "probes.md").write_text(table + "\n")
        report["paths"].append(args.out / "probes.md")
        print("\n" + table)
    if len(labels) > 1 and list(probes) == ["p"] and not missing:  # did a change (RL, another seed) help?
        from ..evaluate.results import paired_table

        table = paired_table([r.row() for r in results], labels, levels)
        (args.out / "paired.md").write_text(table + "\n")
        report["paths"].append(args.out / "paired.md")
        print("\n" + table)
    print(f"\nepisodes   {len(results)} in {wall:.0f} s ({steps / max(wall, 1e-9):.0f} episode-steps/s), {mode}"
          + (f"; {missing} missing (see the logs)" if missing else ""))
    print(f"written    {', '.join(str(p) for p in report['paths'])}")
    starved = [r for r in results if r.starved]
    if starved:  # the nodes' failure, not the model's: the figures above understate it
        print(f"last-eval: {len(starved)} episode(s) truncated for want of an action (a node stopped answering; "
              f"the table counts them as failures, and they are not the model's): "
              + ", ".join(f"{r.method} {r.level} seed {r.seed}" for r in starved[:10])
              + (" ..." if len(starved) > 10 else ""), file=sys.stderr)
    return 1 if missing or starved else 0


if __name__ == "__main__":
    sys.exit(main())
