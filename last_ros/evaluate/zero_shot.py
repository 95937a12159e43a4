"""last-eval's work: zero-shot success of checkpoints on levels they never trained on, in-process or through
the nodes, with its tables and pictures written into cfg.out.

    run(EvalConfig(checkpoints=[...], ...)) -> EvalResult
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from ..progress import Progress
from ..runs import Stopped
from .config import EvalConfig


class EvalStopped(Stopped):
    """An evaluation that could not finish: a bad checkpoint (status 2), the graph failing or a bag that does
    not replay (1). What was recorded is kept; no table is written."""


@dataclass
class EvalResult:
    results: list  # an EpisodeResult per episode played
    tables: list[str]  # the success table, then the probes' or the paired one where made
    paths: list[Path]  # every file written
    wall: float
    mode: str  # "in-process (1 process)", "through the nodes (2 worker(s))"
    missing: int  # episodes asked for and not played
    starved: list = field(default_factory=list)  # episodes truncated for want of an action (the nodes' failure)

    @property
    def status(self) -> int:
        return 1 if self.missing or self.starved else 0

    def lines(self) -> str:
        steps = sum(r.steps for r in self.results)
        return ("\n\n".join(self.tables)
                + f"\n\nepisodes   {len(self.results)} in {self.wall:.0f} s ({steps / max(self.wall, 1e-9):.0f} "
                f"episode-steps/s), {self.mode}" + (f"; {self.missing} missing (see the logs)" if self.missing else "")
                + f"\nwritten    {', '.join(str(p) for p in self.paths)}")

    def warning(self) -> str:
        """What the figures understate, or "": episodes the nodes starved, not the model's failures."""
        s = self.starved
        return (f"{len(s)} episode(s) truncated for want of an action (a node stopped answering; the table counts "
                "them as failures, and they are not the model's): "
                + ", ".join(f"{r.method} {r.level} seed {r.seed}" for r in s[:10]) + (" ..." if len(s) > 10 else "")
                if s else "")


def run(cfg: EvalConfig, progress: bool = True) -> EvalResult:
    """Load every checkpoint (a bad one stops the run before anything plays), play the episodes, write the
    tables and pictures; each checkpoint's line is printed as it starts. KeyboardInterrupt comes through
    with the nodes stopped and the bags closed (evaluate.graph)."""
    import torch

    from ..agent import Checkpoint
    from ..envs.babyai import check_levels
    from ..envs.levels import eval_seeds
    from ..models.checkpoint import CheckpointError, checkpoint_file

    try:
        cfg.check()  # here too: a caller other than last-eval (the demo) need not remember to
    except ValueError as exc:
        raise EvalStopped(str(exc), 2) from None
    levels = check_levels(cfg.levels)
    seeds = {lv: eval_seeds(lv, cfg.episodes, cfg.first_episode) for lv in levels}
    torch.set_num_threads(max(1, cfg.threads))
    try:  # every checkpoint up front: a bad one is an error before anything runs
        ckpts = [Checkpoint(checkpoint_file(c), cfg.device, cfg.window or None) for c in cfg.checkpoints]
    except CheckpointError as exc:
        raise EvalStopped(str(exc), 2) from None
    labels = cfg.label_names or _labels(ckpts)
    return evaluate(ckpts, labels, levels, seeds, cfg, progress=progress)


def _videos(results, labels, cfg: EvalConfig, names=None) -> list[Path]:
    """cfg.videos episodes per level and row, the lowest seeds (chosen by seed, never by outcome), into
    --out/videos/<row>/, each skill captioned with its name (`names`: row -> the checkpoint's). Through the
    nodes each is replayed from its bag and checked step by step against the recorded observations;
    in-process, from its actions."""
    from ..data import load_trajectories
    from .report import file_name
    from .video import episode_frames, fit, result_episode, video_name, write_video

    bags = {} if cfg.in_process else {
        (label, t.provenance.level, t.provenance.seed): t for label in labels
        for t in load_trajectories(cfg.out / "bags" / file_name(label))}
    chosen = {}
    for r in sorted(results, key=lambda r: r.seed):
        mine = chosen.setdefault((r.method, r.level), [])
        if len(mine) < cfg.videos:
            mine.append(r)
    written = []
    for (method, _), rs in chosen.items():
        for r in rs:
            key = (method, r.level, r.seed)
            traj = bags[key] if key in bags else result_episode(r)
            frames, fps, _ = fit(episode_frames(traj, (names or {}).get(method), max_steps=cfg.max_steps or None),
                                 4.0, 60.0)  # <= ~1 min
            written.append(write_video(frames, cfg.out / "videos" / file_name(method) /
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


def evaluate(ckpts, labels, levels, seeds, cfg: EvalConfig, progress: bool = True) -> EvalResult:
    """The episodes of every checkpoint (a row per skill probe) on `levels` at `seeds`, in-process or on the
    graph, and what run() returns."""
    from .graph import GraphRunError, run_on_graph
    from .report import file_name, plain_table, write_report
    from .rollout import in_process_workers, run_shards

    probes = cfg.probes
    runs = {label: probe_runs(ckpt, label, list(probes)) for ckpt, label in zip(ckpts, labels)}
    total = sum(len(r) for r in runs.values()) * len(levels) * cfg.episodes
    workers = in_process_workers(cfg.workers, total) if cfg.in_process else (cfg.workers or 1)
    mode = (f"in-process ({workers} process{'es' if workers > 1 else ''})" if cfg.in_process
            else f"through the nodes ({workers} worker(s))")
    bar = Progress(total, "evaluating", "ep", progress)
    results, t0, graph, shards = [], time.perf_counter(), [], []
    for ckpt, label in zip(ckpts, labels):
        kept = f"{len(ckpt.kept)} kept skills" if ckpt.kept else ("all skills" if ckpt.method.skills else "no skills")
        bar.write(f"{label}: {ckpt.path} ({kept}), {mode}")
        if cfg.in_process:  # every level in one batch of environments (rollout.run_levels), in `workers` shards
            shards += [dict(checkpoint=ckpt, window=cfg.window or None, label=row,
                            max_steps=cfg.max_steps or None, batch=cfg.batch, greedy=not cfg.sample,
                            skills=skills, min_steps=cfg.min_skill_steps) for skills, row in runs[label]]
        else:  # one after another on the same model nodes, each checkpoint swapped in through their lifecycle
            graph.append((ckpt.path, label, ckpt.method.skills, cfg.out / "bags" / file_name(label)))
    if shards:
        results += run_shards(shards, {lv: seeds[lv] for lv in levels}, workers, cfg.threads,
                              on_results=lambda played: bar.update(len(played)))
    if graph:
        try:
            for played in run_on_graph(graph, {lv: seeds[lv].start for lv in levels}, cfg.episodes,
                                       workers=workers, max_steps=cfg.max_steps, greedy=not cfg.sample,
                                       device=cfg.device, action_timeout_s=cfg.action_timeout, say=bar.write,
                                       on_episode=lambda w: bar.update(1), namespace=cfg.namespace,
                                       render=cfg.render, window=cfg.window):
                results += played
        except GraphRunError as exc:
            bar.close()
            raise EvalStopped(str(exc), 1) from None
    bar.close()
    wall = time.perf_counter() - t0
    missing = total - len(results)
    cap = f"episodes capped at {cfg.max_steps} steps" if cfg.max_steps else "each level's own step limit"
    first = f", from its episode {cfg.first_episode}" if cfg.first_episode else ""
    lasting = f", each skill held at least {cfg.min_skill_steps} steps" if cfg.min_skill_steps > 1 else ""
    note = (f"{'Sampled' if cfg.sample else 'Greedy'}, {mode}, {cap}{lasting}; seeds: each level's own evaluation "
            f"block{first} (envs/levels.py eval_seeds).")
    report = write_report(results, levels, cfg.out, note, cfg.max_steps or None, cfg.pictures)
    if cfg.videos:
        from .video import ReplayMismatch

        try:
            names = {row: ckpt.labels for ckpt, label in zip(ckpts, labels) for _, row in runs[label]}
            report["paths"] += _videos(results, labels, cfg, names)
        except ReplayMismatch as exc:  # a bag that does not hold what the simulator does
            raise EvalStopped(str(exc), 1) from None
    tables = [plain_table(report["rows"], levels)]
    if list(probes) != ["p"]:  # do the skill ids carry information? each probe against p's own choices
        from .results import probe_table

        tables.append(probe_table([r.row() for r in results], levels))
        (cfg.out / "probes.md").write_text(tables[-1] + "\n")
        report["paths"].append(cfg.out / "probes.md")
    if len(labels) > 1 and list(probes) == ["p"] and not missing:  # did a change (RL, another seed) help?
        from .results import paired_table

        tables.append(paired_table([r.row() for r in results], labels, levels))
        (cfg.out / "paired.md").write_text(tables[-1] + "\n")
        report["paths"].append(cfg.out / "paired.md")
    return EvalResult(results, tables, report["paths"], wall, mode, missing, [r for r in results if r.starved])
