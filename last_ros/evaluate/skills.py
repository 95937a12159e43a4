"""last-skills' work: a checkpoint's skill library measured and shown (ROS-free).

    run(cfg) -> SkillsResult

1. q decodes the held-out demonstrations; its segment starts are the start states.
2. Steerability (steer.py): every kept skill forced from every start state.
3. The gallery (gallery.py): demonstration segments and forced rollouts per skill.
4. With cfg.oracle, the look-ahead oracle (oracle.py) on cfg.levels, beside p's own choices and a
   baseline's (BC), on the same episodes: what choosing skills well could reach. With cfg.macros, over
   fixed action macros instead (steer.demo_macros): what the look-ahead reaches without the library.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np

import torch

from ..agent import Checkpoint
from ..envs.levels import eval_seeds
from ..nodes.processes import on_parent_gone
from ..options import differences
from ..plots import plot_skill_events
from ..progress import Progress
from .config import SkillsConfig
from .gallery import PER_ROW, demo_segments, write_gallery
from ..tvi.library import q_decoded
from .oracle import Oracle, OracleEpisode
from .report import plain_table, write_report
from .results import paired_table
from .rollout import EpisodeResult, run_levels
from .steer import demo_macros, forced_rollouts, horizon_for, start_states, steer_markdown, summarise


@dataclass
class SkillsResult:
    steer: dict  # steer.summarise's figures
    oracle_table: str = ""  # the oracle, p and the baseline per level (plain text), with cfg.oracle
    paired: str = ""  # the oracle against p (and the baseline) on the same episodes
    oracle_stats: dict = field(default_factory=dict)  # per level: decisions and how each was settled
    paths: list[Path] = field(default_factory=list)
    out: Path = Path(".")

    def lines(self) -> str:
        """The closing summary last-skills prints: the verdict, each skill's event, the oracle's table."""
        s = self.steer
        lines = ["", f"steerability  {s['verdict']}",
                 f"              NMI(skill; event kind) {s['nmi_kind']:.3f}; the choice changes the event kind at "
                 f"{s['differs_kind']:.0%} of {s['starts']} start states (H = {s['horizon']}, {s['seconds']:.0f} s)",
                 f"              the pose it leaves the agent in (place, heading, what it holds) at "
                 f"{s['differs_pose']:.0%}"]
        lines += [f"  skill {r['skill']:>3}: {r['dominant']} {r['dominant_share']:.0%}, no event {r['none_share']:.0%}"
                  for r in s["skills"]]
        if self.oracle_table:
            blind = sum(v["blind"] for v in self.oracle_stats.values())
            decisions = sum(v["decisions"] for v in self.oracle_stats.values())
            lines += ["", self.oracle_table, "", self.paired, "",
                      f"oracle        {decisions} decisions, {blind} without a bot's plan (the skill in force kept)"]
        lines.append(f"written       {', '.join(str(p) for p in self.paths[:3])} and {len(self.paths) - 3} more in "
                     f"{self.out}")
        return "\n".join(lines)


def run(cfg: SkillsConfig, progress: bool = True, say=print) -> SkillsResult:
    cfg.check()
    ckpt = Checkpoint(cfg.checkpoint)
    if not ckpt.method.skills or not ckpt.kept:
        raise ValueError(f"{ckpt.path}: a {ckpt.name} checkpoint has no kept skills to measure")
    trajs, decoded, segmentation = q_decoded(ckpt, cfg.demos, cfg.segmentation or None)
    starts, median = start_states(trajs, decoded, cfg.starts, cfg.seed)
    if not starts:
        raise ValueError(f"--demos {','.join(cfg.demos)}: no demonstrations there")
    H = horizon_for(median, cfg.horizon)
    levels = sorted({s.level for s in starts})
    short = [lv for lv in levels if sum(s.level == lv for s in starts) < cfg.starts]
    say(f"{ckpt.name}: {len(ckpt.kept)} kept skills {ckpt.kept}; {len(starts)} start states on {len(levels)} levels "
        f"from {len(trajs)} demonstrations ({segmentation}); q's median segment {median:g} steps, H = {H}"
        + (f"; fewer than {cfg.starts} start states on {', '.join(short)} (record more demonstrations)" if short
           else ""))
    macros = demo_macros(trajs, decoded, len(ckpt.kept), H) if cfg.macros else None
    if macros is not None and len(macros) < max(len(ckpt.kept), 4):
        raise ValueError(f"--demos: q's segments there hold too few different action sequences for {len(ckpt.kept)} "
                         f"macros")
    if cfg.oracle:  # a stopped run's oracle episodes fit these settings, or nothing is written at all
        _partial(cfg.out / "oracle" / PARTIAL, _oracle_settings(ckpt, H, cfg, macros), create=False)
    film = set(np.linspace(0, len(starts) - 1, min(PER_ROW, len(starts))).round().astype(int).tolist())
    bar = Progress(len(starts) * len(ckpt.kept), "forcing skills", "rollout", progress)
    t0 = time.perf_counter()
    rollouts = forced_rollouts(ckpt, starts, ckpt.kept, H, batch=cfg.batch, film=film, on_done=lambda r: bar.update())
    bar.close()
    summary = summarise(rollouts, starts, ckpt.kept, H)
    summary.update(checkpoint=str(ckpt.path), method=ckpt.name, segmentation=segmentation, seconds=time.perf_counter() - t0,
                   demos=[str(d) for d in cfg.demos])
    cfg.out.mkdir(parents=True, exist_ok=True)
    name = f"{ckpt.name} ({ckpt.path})"
    (cfg.out / "steer.json").write_text(json.dumps(summary, indent=1) + "\n")
    (cfg.out / "steer.md").write_text(steer_markdown(summary, name) + "\n")
    result = SkillsResult(summary, paths=[cfg.out / "steer.md", cfg.out / "steer.json",
                                          plot_skill_events(summary, cfg.out / "skill_events.png")], out=cfg.out)
    if cfg.gallery:
        segments = {k: demo_segments(trajs, decoded, k) for k in ckpt.kept}
        filmed = {k: [r for r in rollouts if r.skill == k and r.frames is not None] for k in ckpt.kept}
        result.paths.append(write_gallery(cfg.out / "gallery", name, summary, segments, filmed, starts))
    if cfg.oracle:
        _oracle(cfg, ckpt, H, result, progress, say, macros)
    return result


def _oracle(cfg: SkillsConfig, ckpt, H: int, result: SkillsResult, progress: bool, say, macros=None) -> None:
    seeds = {lv: list(eval_seeds(lv, cfg.episodes, cfg.first_episode)) for lv in cfg.levels}
    jobs = [(lv, s) for lv in cfg.levels for s in seeds[lv]]
    labels = [f"{ckpt.name} {'macro ' if macros else ''}oracle", f"{ckpt.name} p"]
    results: list[EpisodeResult] = []
    baseline = Checkpoint(cfg.baseline) if cfg.baseline else None
    if baseline is not None:
        labels.append(baseline.name if baseline.name not in (ckpt.name,) else f"{baseline.name} (baseline)")
    bar = Progress(len(jobs) * len(labels), "oracle, p and baseline", "ep", progress)
    # p's own choices (and the baseline), batched: minutes against the oracle's hour
    for model, label in [(ckpt, labels[1])] + ([(baseline, labels[2])] if baseline is not None else []):
        results += run_levels(model, seeds, label, max_steps=cfg.max_steps or None, on_episode=lambda r: bar.update())
    stats: dict = {lv: {"decisions": 0, "completed": 0, "ranked": 0, "blind": 0, "still": 0} for lv in cfg.levels}
    t0 = time.perf_counter()
    out = cfg.out / "oracle"
    done = _partial(out / PARTIAL, _oracle_settings(ckpt, H, cfg, macros))
    bar.update(len(done))
    with (out / PARTIAL).open("a") as log, \
            ProcessPoolExecutor(cfg.workers, mp_context=get_context("spawn"), initializer=_worker_init,
                                initargs=(os.getpid(), str(ckpt.path), H, cfg.max_steps or None, macros)) as pool:
        todo = [job for job in jobs if job not in done]
        for ep in pool.map(_worker_episode, todo):  # each episode kept as it ends: a stopped run resumes
            log.write(json.dumps(asdict(ep)) + "\n")
            log.flush()
            done[(ep.level, ep.seed)] = ep
            bar.update()
    bar.close()
    for job in jobs:
        ep = done[job]
        for key in ("decisions", "completed", "ranked", "blind", "still"):
            stats[ep.level][key] += getattr(ep, key)
        results.append(EpisodeResult(labels[0], ep.level, ep.seed, ep.success, ep.steps, float(ep.success),
                                     ep.truncated, ep.mission, [], ep.skills, []))
    for lv in cfg.levels:
        stats[lv]["success"] = float(np.mean([r.success for r in results if r.method == labels[0] and r.level == lv]))
    over = (f"{len(macros)} fixed action macros (pick up, drop, toggle, and the commonest action sequences of q's "
            f"segments in the demonstrations, at most {H} long; each played blind) in place of {ckpt.name}'s kept "
            f"skills" if macros else
            f"{ckpt.name}'s {len(ckpt.kept)} kept skills (H = {H})")
    note = (f"The look-ahead oracle over {over} beside p's own choices"
            f"{' and ' + labels[2] if baseline else ''}, greedy, on last-eval's seeds"
            f"{f' from episode {cfg.first_episode}' if cfg.first_episode else ''}; the oracle took "
            f"{time.perf_counter() - t0:.0f} s.")
    report = write_report(results, cfg.levels, out, note, cfg.max_steps or None)
    result.oracle_table = plain_table(report["rows"], cfg.levels)
    rows = [r.row() for r in results]
    result.paired = paired_table(rows, labels, cfg.levels)
    (out / "paired.md").write_text(result.paired + "\n")
    result.oracle_stats = stats
    (out / "oracle.json").write_text(json.dumps({"horizon": H, "labels": labels, "levels": stats, "macros": macros,
                                                 "config": {k: str(v) for k, v in asdict(cfg).items()}}, indent=1) + "\n")
    result.paths += report["paths"] + [out / "paired.md", out / "oracle.json"]


PARTIAL = "partial.jsonl"  # the oracle's finished episodes, one a line after a line of the settings they need


def _oracle_settings(ckpt, H: int, cfg: SkillsConfig, macros=None) -> dict:
    """What an oracle episode depends on besides its level and seed."""
    return {"checkpoint": str(ckpt.path), "horizon": H, "max_steps": cfg.max_steps, "unchanged": "last",
            **({"macros": [list(m) for m in macros]} if macros else {})}


def _partial(path: Path, settings: dict, create: bool = True) -> dict:
    """{(level, seed): OracleEpisode} of an earlier, stopped run with the same settings (with `create`, a new
    file with its settings line where there is none); ValueError naming what differs, so episodes of two
    settings never mix."""
    if not path.exists():
        if create:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(settings) + "\n")
        return {}
    lines = path.read_text().splitlines()
    there = json.loads(lines[0])
    if there != settings:
        raise ValueError(f"{path}: made with other settings ({', '.join(differences(there, settings))}); "
                         "give another --out")
    done = {}
    for line in lines[1:]:
        try:
            ep = OracleEpisode(**json.loads(line))
        except (ValueError, TypeError):
            continue  # a line cut by the stop: that episode is played again
        done[(ep.level, ep.seed)] = ep
    return done


_WORKER: dict = {}


def _worker_init(parent: int, path: str, horizon: int, max_steps: int | None, macros=None) -> None:
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    on_parent_gone(parent, lambda: os._exit(1))  # a killed last-skills left its workers playing on
    _WORKER["oracle"] = Oracle(Checkpoint(path), horizon, max_steps, macros)


def _worker_episode(job):
    level, seed = job
    return _WORKER["oracle"].episode(level, seed)
