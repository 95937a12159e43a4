"""Online RL runs compared (last-rl-report's work) and the bands over seeds the experiment's report draws too:
each method's held-out success with 95% t-intervals over its seeds, the change from start to end paired on
the same held-out episodes, and the steps each seed needs to reach a target.

    run(ReportConfig(runs=["flat=runs/rl/flat-s*", "last=runs/rl/last-s*"])) -> RLReport
"""

from __future__ import annotations

import csv
import glob
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..evaluate.report import short
from .config import ReportConfig


def _t95(n: int) -> float:
    """Student's t, 97.5% quantile, for n - 1 degrees of freedom (n seeds)."""
    table = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}
    return table.get(n, 1.96)


def _over_seeds(points: list[dict]) -> dict:
    """Mean held-out success of one evaluation per seed, with a 95% t-interval, at their mean step."""
    import numpy as np

    v = np.array([p["success"] for p in points])
    half = _t95(len(v)) * v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0
    return {"steps": float(np.mean([p["steps"] for p in points])), "success": float(v.mean()),
            "low": max(0.0, v.mean() - half), "high": min(1.0, v.mean() + half)}


def _pct(point: dict) -> str:
    return f"{100 * point['success']:.0f} [{100 * point['low']:.0f}, {100 * point['high']:.0f}]"


def _end(seeds: list[list[dict]]) -> dict:
    """The end of the budget: each seed's final evaluation, mean and 95% t-interval over the seeds."""
    return _over_seeds([c[-1] for c in seeds])


def rl_band(seeds: list[list[dict]], every: int, budget: int) -> list[dict]:
    """One method's curve on one task, mean and 95% t-interval over the seeds. Each seed evaluates after its
    rounds of episodes, so at its own steps: those are interpolated linearly to every `every` steps below the
    budget, and the last point is each seed's final evaluation (the table's end of the budget)."""
    import numpy as np

    def at(g: int, c: list[dict]) -> dict:
        return {"steps": g, "success": float(np.interp(g, [p["steps"] for p in c], [p["success"] for p in c]))}

    grid = range(0, min(budget, min(c[-1]["steps"] for c in seeds) + 1), every)  # where every seed has been
    return [_over_seeds([at(g, c) for c in seeds]) for g in grid] + [_end(seeds)]


def rl_table(curves: dict) -> list[str]:
    """The markdown table of online RL: a row per method, a column per task and their average. A cell is the
    held-out success at 0 steps, then at the end of the budget with a 95% t-interval over the seeds.
    `curves[(task, method)]` is the list of the seeds' curves (each a list of evaluations)."""
    tasks, methods = list(dict.fromkeys(t for t, _ in curves)), list(dict.fromkeys(m for _, m in curves))
    md = ["| method | " + " | ".join(short(t) for t in tasks) + " | avg |", "|---" * (len(tasks) + 2) + "|"]
    for m in methods:
        cells, ends = [], []
        for t in tasks:
            seeds = curves.get((t, m))
            if not seeds:
                cells.append("")
                continue
            start = sum(c[0]["success"] for c in seeds) / len(seeds)
            cells.append(f"{100 * start:.0f} → {_pct(_end(seeds))}")
            ends.append([c[-1] for c in seeds])
        n = min(map(len, ends)) if ends and len(ends) == len(tasks) else 0
        # the average over the tasks, per seed; its interval is over those per-seed averages
        avg = _over_seeds([{"steps": 0, "success": sum(e[s]["success"] for e in ends) / len(ends)}
                           for s in range(n)]) if n else None
        md.append(f"| {m} | " + " | ".join(cells) + f" | {_pct(avg) if avg else ''} |")
    return md


def runs_of(spec: str) -> tuple[str, list[Path]]:
    """NAME=FOLDER[,FOLDER...] (each may be a glob) as the method's name and its run folders, sorted."""
    name, sep, folders = spec.partition("=")
    if not sep or not name or not folders:
        raise ValueError(f"{spec!r}: give NAME=FOLDER[,FOLDER...] (a folder may be a glob)")
    found = []
    for pattern in folders.split(","):
        matches = sorted(glob.glob(pattern)) or ([pattern] if Path(pattern).exists() else [])
        if not matches:
            raise ValueError(f"{name}: {pattern}: no such run folder")
        found += [Path(m) for m in matches]
    return name, found


def load_run(folder: Path) -> dict:
    """A run's level and curve, from the curve.csv last-rl writes at each evaluation (a copy of the file alone
    will do); the level from rl_state.pt where curve.csv is older than its level column."""
    path = folder / "curve.csv"
    if not path.is_file():
        raise ValueError(f"{folder}: no curve.csv (not a last-rl --out folder, or it has not evaluated yet)")
    text = ("level", "won", "won_sampled")
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        missing = {"steps", "success"} - set(rows[0] if rows else ())
        if rows and missing:
            raise ValueError(f"without the columns {', '.join(sorted(missing))}")
        curve = [{k: v if k in text else float(v) for k, v in r.items() if v not in ("", None)} for r in rows]
        for p in curve:
            p["steps"] = int(p["steps"])
    except (ValueError, csv.Error) as exc:
        raise ValueError(f"{path}: not a last-rl curve ({exc})") from None
    if not curve:
        raise ValueError(f"{path}: no evaluation yet")
    level = curve[0].get("level") or _level_of_state(folder)
    return {"folder": folder, "level": level, "curve": curve}


def _level_of_state(folder: Path) -> str:
    import torch

    path = folder / "rl_state.pt"
    if not path.is_file():
        raise ValueError(f"{folder}: its curve.csv names no level and there is no rl_state.pt beside it")
    try:  # mapped, not read: the state holds the whole replay
        return torch.load(path, map_location="cpu", weights_only=True, mmap=True)["config"]["level"]
    except Exception as exc:
        raise ValueError(f"{path}: not a last-rl state ({type(exc).__name__})") from None


def cut(curve: list[dict], budget: int) -> list[dict]:
    """The evaluations at or below `budget` steps."""
    return [p for p in curve if p["steps"] <= budget]


def paired_change(curves: list[list[dict]], draws: int) -> str:
    """End minus start on the same held-out episodes, over the seeds, in points: the mean of each seed's mean
    change, and a 95% interval of the project's paired bootstrap (evaluate.results), each seed's start and end
    drawn together and the same episodes for both."""
    from ..evaluate.results import MethodResult, paired_difference

    if any("won" not in c[0] or "won" not in c[-1] for c in curves):
        return "(no episode outcomes kept)"  # runs from before the curve kept them
    if any(len(c[0]["won"]) != len(c[-1]["won"]) or len(c[0]["won"]) != len(curves[0][0]["won"]) for c in curves):
        raise ValueError("the runs' evaluations played different numbers of held-out episodes")
    at = lambda i: MethodResult("", [{"": np.array([int(x) for x in c[i]["won"]])} for c in curves])  # noqa: E731
    d, low, high = paired_difference(at(-1), at(0), [""], draws, same_seeds=True)[""]
    return f"{100 * d:+.1f} [{100 * low:+.1f}, {100 * high:+.1f}]"


def steps_to(curve: list[dict], target: float) -> int | None:
    """The first evaluation's steps at which held-out success reaches `target` (a fraction), or None."""
    return next((p["steps"] for p in curve if p["success"] >= target - 1e-9), None)


def report(methods: dict[str, list[dict]], cfg: ReportConfig) -> tuple[list[str], dict]:
    """The markdown lines of the comparison and the bands to draw ({method: band})."""
    budget = cfg.budget or min(r["curve"][-1]["steps"] for runs in methods.values() for r in runs)
    short = [r for runs in methods.values() for r in runs if r["curve"][-1]["steps"] < budget]
    if short:  # its end would be an earlier point than the others'
        raise ValueError(f"--budget {budget:,}: {short[0]['folder']} has evaluated only to "
                         f"{short[0]['curve'][-1]['steps']:,} steps")
    curves = {m: [cut(r["curve"], budget) for r in runs] for m, runs in methods.items()}
    if any(not c for cs in curves.values() for c in cs):
        raise ValueError(f"--budget {budget:,}: before a run's first evaluation")
    target = cfg.target / 100 if cfg.target else max(
        float(np.mean([c[0]["success"] for c in cs])) for cs in curves.values()) + 0.05
    grid = sorted({p["steps"] for cs in curves.values() for c in cs for p in c})
    folders = [r["folder"].resolve() for runs in methods.values() for r in runs]
    top = Path(os.path.commonpath(folders)) if len(folders) > 1 else folders[0].parent
    name = lambda r: r["folder"].resolve().relative_to(top).as_posix()  # noqa: E731  the part that tells runs apart
    pct = lambda v: f"{100 * v:.1f}"  # noqa: E731
    md = ["Greedy held-out success (%) of each seed at each evaluation:", "",
          "| method | run | " + " | ".join(f"{g / 1000:g}k" for g in grid) + " | end - start, paired |",
          "|---" * (len(grid) + 3) + "|"]
    for m, cs in curves.items():
        for r, c in zip(methods[m], cs):
            at = {p["steps"]: p["success"] for p in c}
            md.append(f"| {m} | {name(r)} | " + " | ".join(pct(at[g]) if g in at else "" for g in grid)
                      + f" | {paired_change([c], cfg.draws)} |")
    md += ["", f"Over the seeds, to {budget:,} steps (t-interval over the seeds; the paired change a bootstrap over "
               f"the seeds and their episodes); steps to {100 * target:.1f}% held-out success:", "",
           "| method | seeds | start | end | end - start, paired | steps to the target, per seed |",
           "|---|---|---|---|---|---|"]
    bands = {}
    for m, cs in curves.items():
        every = min(b["steps"] - a["steps"] for c in cs for a, b in zip(c, c[1:])) if max(map(len, cs)) > 1 else 1
        bands[m] = band = rl_band(cs, int(every), budget)
        reach = [steps_to(c, target) for c in cs]
        spread = f" [{pct(band[-1]['low'])}, {pct(band[-1]['high'])}]" if len(cs) > 1 else " (one seed)"
        md.append(f"| {m} | {len(cs)} | {pct(band[0]['success'])} | {pct(band[-1]['success'])}{spread} | "
                  f"{paired_change(cs, cfg.draws)} | "
                  + ", ".join(f"{s:,}" if s is not None else f"not by {budget:,}" for s in reach) + " |")
    return md, bands


@dataclass
class RLReport:
    level: str
    text: str  # report.md: the per-seed table and the one over the seeds
    paths: list[Path]  # written into cfg.out, if given

    def lines(self) -> str:
        return self.text + (f"\nwritten    {', '.join(map(str, self.paths))}" if self.paths else "")


def run(cfg: ReportConfig) -> RLReport:
    """last-rl-report after parsing: read every run, compare, write report.md and curves.png into cfg.out.
    ValueError names a run or setting that cannot be compared."""
    cfg.check()
    methods = {}
    for spec in cfg.runs:
        name, folders = runs_of(spec)
        if name in methods:
            raise ValueError(f"{name}: given twice; give each method once, its runs comma-separated")
        methods[name] = [load_run(f) for f in folders]
    seen = [r["folder"].resolve() for runs in methods.values() for r in runs]
    twice = sorted({str(f) for f in seen if seen.count(f) > 1})
    if twice:  # a run counted twice would count as two seeds
        raise ValueError(f"{twice[0]}: given more than once; give each run once")
    levels = sorted({r["level"] for runs in methods.values() for r in runs})
    if len(levels) > 1:  # their held-out episodes differ: nothing is paired or comparable
        raise ValueError(f"runs of different levels ({', '.join(levels)}): compare the runs of one level")
    md, bands = report(methods, cfg)
    text = "\n".join([f"# Online RL on {levels[0]}", "", *md, ""])
    paths = []
    if cfg.out:
        from ..plots import plot_rl_curves

        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.md").write_text(text)
        plot_rl_curves(bands, out / "curves.png", cfg.title or f"{levels[0]}: mean and 95% interval over the seeds")
        paths = [out / "report.md", out / "curves.png"]
    return RLReport(levels[0], text, paths)
