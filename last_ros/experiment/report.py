"""RESULTS.md from a finished `last-experiment`: the tables, the claims checked, the pictures.

ROS-free. Reads the stages' outputs (checkpoints, validation and evaluation
episodes) where the plan puts them; computes nothing that the stages did not
store but statistics.
"""

from __future__ import annotations

import csv
import os
import platform
import shlex
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from ..envs.levels import EVAL_LEVELS
from ..tvi.library import library_markdown, library_picture, skill_library
from ..evaluate.report import read_jsonl, short
from ..evaluate.results import cell, from_rows, paired_difference, summarise, table1
from ..models.checkpoint import load_checkpoint
from ..plots import plot_lambda, plot_rl_curves, plot_success
from ..rl.report import rl_band, rl_table
from ..tvi.metrics import current_names
from .config import results_path
from .plan import Plan, RLRun, TrainRun, variant_order, variant_text

PAPER_LAST, PAPER_BC = 43, 34


@dataclass
class Sitting:
    """What the report says about how it was made: the command line and the stages' times (timings.json)."""
    argv: list[str]
    timings: dict


def _rows(path: Path) -> list[dict]:
    return [r.row() for r in read_jsonl(path / "episodes.jsonl")]


def _metrics(run: TrainRun, epoch: int) -> dict:
    """The run's metrics.csv row of `epoch`, numbers as floats."""
    with open(run.folder / "metrics.csv") as f:
        row = next(r for r in csv.DictReader(f) if int(r["epoch"]) == epoch)
    return {k: float(v) for k, v in row.items() if v not in ("", None)}


def _final(run: TrainRun, epoch: int) -> dict:
    """A snapshot's kept skills and q's statistics (segments per trajectory) over the demonstrations."""
    state = load_checkpoint(run.folder / f"checkpoint_e{epoch}.pt")
    return {"kept": len(state.get("kept_skills", {})), **current_names(state.get("final", {}))}


def rl_section(plan: Plan, rl: list[RLRun], pics: Path) -> list[str]:
    """Online RL: success against environment steps per task, mean and 95% interval over seeds."""
    import torch

    cfg = plan.cfg
    curves = {(r.task, r.method): [] for r in rl}
    for r in rl:
        curves[r.task, r.method].append(
            torch.load(r.folder / "rl_state.pt", map_location="cpu", weights_only=True)["curve"])
    cap = rl[0].config.max_steps
    steps = [c[-1]["steps"] for seeds in curves.values() for c in seeds]
    md = ["", "## Online RL on downstream tasks (step 4)", "",
          f"`last-rl` from each method's seed-0 checkpoint at its chosen length (a budget of {cfg.rl_steps} "
          f"environment steps, whose last round of episodes runs to its end: {min(steps)} to {max(steps)} steps; "
          f"{cfg.rl_seeds} seeds, held-out success over {cfg.rl_eval_episodes} episodes every {cfg.rl_eval_every} "
          f"steps, episodes capped at {cap} steps); `bc` fine-tunes BC over actions near itself, "
          "`flat` is SAC from scratch. Each cell: success at 0 steps (mean over the seeds) → at the "
          "end of the budget, mean and a 95% t-interval over the seeds; `avg` averages the tasks per seed. "
          "Held-out episodes stop at that cap, so the success at 0 steps is below Table 1's, where each level has "
          "its own step limit. In the pictures and the CSV, the seeds' evaluations, which fall after their rounds "
          f"of episodes at slightly other steps, are interpolated to every {cfg.rl_eval_every} steps; the last "
          "point is each seed's final evaluation, as in the table.", "", *rl_table(curves), ""]
    rows_csv = []
    for task in dict.fromkeys(t for t, _ in curves):
        bands = {}
        for (t, m), seeds in curves.items():
            if t != task:
                continue
            bands[m] = rl_band(seeds, cfg.rl_eval_every, cfg.rl_steps)
            rows_csv += [[task, m, round(b["steps"]), f"{b['success']:.4f}", f"{b['low']:.4f}",
                          f"{b['high']:.4f}", len(seeds)] for b in bands[m]]
        pic = plot_rl_curves(bands, pics / f"rl_{short(task)}.png", f"{short(task)}: held-out success, "
                                                                    f"mean and 95% over {cfg.rl_seeds} seeds")
        md += [f"![online RL on {short(task)}](results/{pic.name})", ""]
    with open(pics / "rl_curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "method", "steps", "success", "low95", "high95", "seeds"])
        w.writerows(rows_csv)
    md.append("Curves as CSV: [results/rl_curves.csv](results/rl_curves.csv).")
    return md


def write_results(plan: Plan, sitting: Sitting, runs: list[TrainRun], choice: dict, rl: list[RLRun] | None = None,
                  pending: list[TrainRun] | None = None) -> Path:
    """The report at the plan's --results, pictures in results/ beside it; `pending`: runs still to come."""
    cfg, levels = plan.cfg, list(EVAL_LEVELS)
    out = results_path(cfg)
    pics = out.parent / "results"
    pics.mkdir(parents=True, exist_ok=True)
    variant, best = choice["variant"], choice["best"]
    main = {m: [r for r in runs if r.method == m and (m != "last" or r.variant == variant)] for m in cfg.methods}
    epoch = {m: best[(m, rs[0].variant)][0] for m, rs in main.items() if rs}
    results = {m: from_rows(m, [_rows(plan.evaluation("eval", r, [epoch[m]])) for r in rs], levels)
               for m, rs in main.items() if rs}
    summary = {m: summarise(res, levels) for m, res in results.items()}

    md = ["# Results: LAST on BabyAI, zero-shot (Table 1)", "",
          f"Made by `last-experiment {shlex.join(sitting.argv)}` on {time.strftime('%Y-%m-%d')}, "
          f"commit {_commit((out, pics))}, on {platform.node()} ({_machine()}). Time of each stage, its jobs added "
          f"up ({cfg.jobs} run side by side) "
          "over every sitting: " + ", ".join(f"{k} {v / 60:.0f} min" for k, v in sitting.timings.items()
                                             if k not in ("wall", "total", "sittings"))
          + f"; wall time: {wall_time(sitting.timings) / 60:.0f} min over {len(sitting.timings.get('sittings', {}))} "
            "sitting(s)" + (" and earlier ones whose times were kept as totals" if "wall" in sitting.timings
                            or "total" in sitting.timings else "") + ".", "",
          f"Training: {len(plan.levels)} training levels x {cfg.demos_per_level} demonstrations (recorded through the "
          f"nodes; seeds from 1,000,000), initial segmentation `rules`, model size {cfg.size}, {cfg.epochs} epochs "
          f"with snapshots at {', '.join(map(str, cfg.snapshots))}. LAST and BC: {cfg.seeds} training seeds; the "
          f"others: {cfg.other_seeds}. Evaluation: {cfg.eval_episodes} episodes per level, each level its own seed "
          "block, greedy, " + (f"at most {cfg.eval_max_steps} steps" if cfg.eval_max_steps else
                               "each level's own step limit") + ", in-process (the same episodes as through the nodes: "
          "tests/test_eval_cli.py). Every interval is 95%, a bootstrap over training seeds and evaluation episodes.",
          *(["", f"**So far.** LAST's variant study ({', '.join(r.name for r in pending)}) is still to train "
                 "and be validated; until then LAST is App. E's MDL at lambda 0.1, and the online RL runs after "
                 "it."] if pending else []),
          "", "## Table 1", "",
          table1([(m, results[m].seeds, summary[m]) for m in cfg.methods if m in results], levels), "",
          f"Each method at the training length chosen on validation ({', '.join(f'{m}: {e}' for m, e in epoch.items())}"
          f" epochs); LAST with {variant_text(variant)}, chosen on validation among "
          + ", ".join(variant_text(v) for v in sorted({r.variant for r in runs if r.method == "last"},
                                                       key=variant_order)) + "."]
    if "last" in results and "bc" in results:
        d = paired_difference(results["last"], results["bc"], levels)
        avg = d["avg"]
        md += ["", "## LAST - BC, paired by level and evaluation seed", "",
               "| " + " | ".join(short(lv) for lv in levels) + " | avg |", "|" + "---|" * (len(levels) + 1),
               "| " + " | ".join(cell(d[c], True) for c in [*levels, "avg"]) + " |", "",
               "The claims, checked:", "",
               f"- LAST's average at least 9 points above our BC (the paper: {PAPER_LAST} against {PAPER_BC}): "
               f"{100 * avg[0]:+.1f} points, **{'holds' if avg[0] >= 0.09 else 'does not hold'}**.",
               f"- The paired difference's interval above zero: [{100 * avg[1]:+.1f}, {100 * avg[2]:+.1f}], "
               f"**{'holds' if avg[1] > 0 else 'does not hold'}**.",
               f"- LAST's average at least 65: {100 * summary['last']['avg'][0]:.1f}, "
               f"**{'holds' if summary['last']['avg'][0] >= 0.65 else 'does not hold'}**."]
    # how each method trained, at its chosen length (seed 0; validation demonstrations of the training levels)
    md += ["", "## Training (seed 0, at the chosen length)", "",
           "| method | epoch | action accuracy under q | under p's rollout | compression term per step | "
           "beta = 1 per step, q / p's rollout |", "|---|---|---|---|---|---|"]
    for m, rs in main.items():
        row = _metrics(rs[0], epoch[m])
        comp = next((f"{row[k]:.4f} ({k})" for k in ("mdl", "mdl-prior", "love") if k in row), "")
        switch = f"{row['switch_q']:.3f} / {row['switch_p']:.3f}" if "switch_p" in row else ""
        acc_p = f"{100 * row['acc_p']:.1f}%" if "segments" in row else "(no skills)"
        md.append(f"| {m} | {epoch[m]} | {100 * row['acc_q']:.1f}% | {acc_p} | {comp} | {switch} |")
    # the ablations (App. F) beside LAST and LAST without MDL
    names = [m for m in ["last", "last-no-mdl", *cfg.methods] if m in results and m not in ("bc", "love", "lisa")]
    names = list(dict.fromkeys(names))
    md += ["", "## Ablations (App. F)", "", "Skills kept and q's segments per demonstration at the chosen length, "
           "beside those of the initial segmentation the method trained with (`rules`; the expert's "
           "subgoals for last-expert-subgoals; every step where there is none).", "",
           "| method | avg | skills kept | segments per demonstration (initial segmentation's) |", "|---|---|---|---|"]
    for m in names:
        f = _final(main[m][0], epoch[m])
        segs = f"{f.get('segments', 0):.1f} ({f.get('segments_initial', 0):.1f})" if "segments" in f else ""
        md.append(f"| {m} | {cell(summary[m]['avg'])} | {f['kept']} | {segs} |")
    # validation: the choices
    md += ["", "## Validation (the choices)", "",
           f"Levels: {', '.join(short(lv) for lv in cfg.val_levels)}; {cfg.val_episodes} episodes each (held-out "
           f"seeds), at most {cfg.val_max_steps} steps. Success, mean over the training seeds:", "",
           "| run | " + " | ".join(f"epoch {e}" for e in cfg.snapshots) + " | chosen |",
           "|---|" + "---|" * (len(cfg.snapshots) + 1)]
    for (m, v), (e_best, mean) in sorted(best.items()):
        label = m + (f" ({variant_text(v)})" if m == "last" else "")
        md.append(f"| {label} | " + " | ".join(f"{100 * mean[e]:.1f}" for e in cfg.snapshots) + f" | {e_best} |")
    # LAST's variants: the lambda study (App. E's MDL, as the paper's), any other compression term, the studies
    last0 = sorted((r for r in runs if r.method == "last" and r.seed == 0),
                   key=lambda r: variant_order(r.variant))
    if len(last0) > 1:
        rows = []
        for r in last0:
            e = best[("last", r.variant)][0]
            f = _final(r, e)
            ev = summarise(from_rows("last", [_rows(plan.evaluation("eval", r, [e]))], levels), levels)["avg"]
            rows.append({"variant": r.variant, "compression": r.variant[0], "lambda": r.variant[1],
                         "kept": f["kept"],
                         "segments": f.get("segments", 0), "segments_initial": f.get("segments_initial", 0),
                         "val": best[("last", r.variant)][1][e], "eval": ev})
        md += ["", "## LAST's variants: the lambda study, the compression term and the studies (seed 0)", "",
               "| compression | lambda | setting | skills kept | segments per demonstration | validation success | "
               "zero-shot avg |", "|---|---|---|---|---|---|---|"]
        md += [f"| {r['variant'][0]} | {r['lambda']:g} | {r['variant'][2] or 'default'} | {r['kept']} | "
               f"{r['segments']:.1f} (initial: {r['segments_initial']:.1f}) | {100 * r['val']:.1f} | {cell(r['eval'])} |"
               for r in rows]
        md += ["", "The paper: 4-5 skills at lambda 1, 9-11 at 0.1, 15-20 at 0.01 (App. E's MDL). The zero-shot "
               "column is reported, not used: the variant was chosen on validation."]
        # App. E's term (the paper's study) and any other compression term given at several lambdas
        study = [r for r in rows if not r["variant"][2]
                 and sum(x["compression"] == r["compression"] and not x["variant"][2] for x in rows) > 1]
        if study:
            a, b = plot_lambda(study, pics / "lambda_skills.png", pics / "lambda_success.png")
            md += ["", f"![skills and segments against lambda](results/{a.name}) "
                       f"![success against lambda](results/{b.name})"]
    # pictures of the main table
    plot_success([{"method": m, **{c: summary[m][c] for c in [*levels, "avg"]}} for m in results], levels,
                 pics / "success.png", "zero-shot success, 95% intervals over seeds and episodes")
    md += ["", "## Pictures", "", "![success per level](results/success.png)", ""]
    for m, rs in main.items():
        for name in ("curves.png", "skill_actions.png"):
            src = rs[0].folder / name
            if src.exists():
                shutil.copy(src, pics / f"{m}_{name}")
        md.append(f"- {m}: [learning curves](results/{m}_curves.png)")
    # the skill libraries
    md += ["", "## The skill libraries", "", "q's segmentation of every demonstration by each method's seed-0 run "
           "at its chosen length; annotations are the pieces of its initial segmentation the skill covers (the "
           "`rules` pieces, for a method that trains without them too; the expert's subgoals for last-expert-subgoals), "
           "step numbers dropped.", ""]
    for m in names + [x for x in ("love", "lisa") if x in results]:
        lib = skill_library(main[m][0].folder / f"checkpoint_e{epoch[m]}.pt", plan.bags())
        pic = library_picture(lib, pics / f"{m}_library.png")
        md += [f"### {m}", "", library_markdown(lib), "", f"![{m}'s skills](results/{pic.name})", ""]
    if rl:
        md += rl_section(plan, rl, pics)
    out.write_text("\n".join(md) + "\n")
    return out


def wall_time(timings: dict) -> float:
    """Seconds during which at least one sitting ran (the union of their intervals: two sittings at once
    count once), plus the totals that sittings before the intervals were kept left behind."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(timings.get("sittings", {}).values()):
        if b > end:
            total += b - max(a, end)
            end = b
    return total + timings.get("wall", 0) + timings.get("total", 0)


def _commit(own: tuple[Path, ...], repo: Path | None = None) -> str:
    """HEAD, and whether the code differs from it: the report's `own` files (RESULTS.md and its pictures
    folder, written by an earlier report of this run, or the one before) are not the code that made it."""
    repo = (repo or Path(__file__).resolve().parents[2]).resolve()
    ours = [":(exclude)" + str(p.resolve().relative_to(repo)) for p in own if p.resolve().is_relative_to(repo)]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=repo).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", *ours],
                               capture_output=True, text=True, cwd=repo).stdout.strip()
        return head + (" (with uncommitted changes)" if dirty else "") if head else "unknown"
    except OSError:
        return "unknown"


def _machine() -> str:
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{os.cpu_count()} cores, {gpu}, torch {torch.__version__}"
