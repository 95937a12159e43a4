"""Step 3's report: zero-shot success in the shape of the paper's Table 1, per-episode rows, pictures.

ROS-free. Success on a level is a binomial proportion: its 95% interval is
Wilson's. The average over levels is the mean of the levels' rates; its
interval adds the levels' Wilson half-widths in quadrature (each side on its
own), as for a mean of independent estimates.
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from pathlib import Path

from ..envs.babyai import Episode
from ..plots import plot_episode, plot_success, plot_transitions
from ..tvi.library import segments
from .rollout import EpisodeResult

# Table 1 of the paper (zero-shot success %, BabyAI).
PAPER_LEVELS = ("BabyAI-BossLevel-v0", "BabyAI-MiniBossLevel-v0", "BabyAI-Synth-v0", "BabyAI-SynthLoc-v0",
                "BabyAI-SynthSeq-v0")
PAPER = {
    "BC": (25, 23, 53, 48, 20, 34),
    "LOVE": (27, 31, 40, 63, 25, 37),
    "LISA": (27, 26, 49, 49, 27, 36),
    "LAST w/o MDL": (38, 38, 42, 54, 28, 40),
    "LAST": (36, 34, 48, 66, 32, 43),
}
Z = 1.959964  # the normal 97.5% quantile


def wilson(successes: int, n: int) -> tuple[float, float, float]:
    """(rate, low, high): the proportion and its 95% Wilson score interval."""
    if n == 0:
        return (float("nan"),) * 3
    p = successes / n
    centre = (p + Z * Z / (2 * n)) / (1 + Z * Z / n)
    half = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / (1 + Z * Z / n)
    # the bounds hold the rate itself: at 0 or n of n, rounding put them a hair on its wrong side
    return p, min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


def summarise(results: list[EpisodeResult], levels: list[str]) -> list[dict]:
    """One row per method: {"method", level: (rate, low, high, n), "avg": (rate, low, high, n)}."""
    rows = []
    for method in dict.fromkeys(r.method for r in results):
        row = {"method": method}
        for lv in levels:
            mine = [r for r in results if r.method == method and r.level == lv]
            row[lv] = (*wilson(sum(r.success for r in mine), len(mine)), len(mine))
        cells = [row[lv] for lv in levels if row[lv][3]]
        if cells:
            L = len(cells)
            mean = sum(c[0] for c in cells) / L
            below = math.sqrt(sum((c[0] - c[1]) ** 2 for c in cells)) / L
            above = math.sqrt(sum((c[2] - c[0]) ** 2 for c in cells)) / L
            row["avg"] = (mean, max(0.0, mean - below), min(1.0, mean + above), sum(c[3] for c in cells))
        else:
            row["avg"] = (float("nan"),) * 3 + (0,)
        rows.append(row)
    return rows


def file_name(label: str) -> str:
    """A run's label as a file-name part."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label)


def short(level: str) -> str:
    return level.removeprefix("BabyAI-").removesuffix("-v0").replace("Level", "")


def markdown_table(rows: list[dict], levels: list[str], note: str = "") -> str:
    """Table 1's shape: the paper's rows (where the levels are the paper's), then ours with 95% intervals."""
    head = "| model | " + " | ".join(short(lv) for lv in levels) + " | avg |"
    lines = [head, "|" + "---|" * (len(levels) + 2)]
    if list(levels) == list(PAPER_LEVELS):
        lines += [f"| {name} (paper) | " + " | ".join(str(v) for v in vals) + " |" for name, vals in PAPER.items()]
    cell = lambda c: f"{100 * c[0]:.0f} [{100 * c[1]:.0f}, {100 * c[2]:.0f}]"  # noqa: E731
    lines += [f"| **{row['method']}** | " + " | ".join(cell(row[c]) for c in [*levels, "avg"]) + " |" for row in rows]
    n = sorted({row[lv][3] for row in rows for lv in levels})
    lines.append("")
    lines.append(f"Zero-shot success (%), {'/'.join(map(str, n))} episodes per level; ours with 95% intervals "
                 "(Wilson per level; the average's from the levels' variances)." + (f" {note}" if note else ""))
    return "\n".join(lines)


def plain_table(rows: list[dict], levels: list[str]) -> str:
    """The same numbers for a terminal."""
    paper = list(levels) == list(PAPER_LEVELS)
    w = max([10] + [len(r["method"]) for r in rows] + [len(n) + 8 for n in PAPER if paper])
    out = [f"{'model':<{w}} " + " ".join(f"{short(lv):>15}" for lv in levels) + f" {'avg':>15}"]
    if paper:
        for name, vals in PAPER.items():
            out.append(f"{name + ' (paper)':<{w}} " + " ".join(f"{v:>15}" for v in vals))
    for row in rows:
        out.append(f"{row['method']:<{w}} " + " ".join(
            f"{f'{100 * row[c][0]:.0f} [{100 * row[c][1]:.0f}-{100 * row[c][2]:.0f}]':>15}" for c in [*levels, "avg"]))
    return "\n".join(out)


def write_table_csv(rows: list[dict], levels: list[str], path: Path) -> Path:
    """table.csv: one row per model and level (and avg), the paper's rows first on Table 1's levels."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "level", "episodes", "success", "low95", "high95"])
        if list(levels) == list(PAPER_LEVELS):
            for name, vals in PAPER.items():
                for lv, v in zip([*levels, "avg"], vals):
                    w.writerow([f"{name} (paper)", lv, "", v / 100, "", ""])
        for row in rows:
            for c in [*levels, "avg"]:
                rate, low, high, n = row[c]
                w.writerow([row["method"], c, n, f"{rate:.4f}", f"{low:.4f}", f"{high:.4f}"])
    return path


def write_jsonl(results: list[EpisodeResult], path: Path) -> Path:
    with open(path, "w") as f:
        for r in results:
            f.write(json.dumps(r.row()) + "\n")
    return path


def read_jsonl(path: Path) -> list[EpisodeResult]:
    """episodes.jsonl back as EpisodeResults."""
    fields = set(EpisodeResult.__dataclass_fields__)
    with open(path) as f:
        return [EpisodeResult(**{k: v for k, v in json.loads(line).items() if k in fields}) for line in f if line.strip()]


def transitions(results: list[EpisodeResult]) -> Counter:
    """(k_t-1, k_t) counts over every step after the first where p ended a skill."""
    counts = Counter()
    for r in results:
        for t in range(1, len(r.betas)):
            if r.betas[t]:
                counts[(r.skills[t - 1], r.skills[t])] += 1
    return counts


def episode_picture(result: EpisodeResult, path: Path, max_steps: int | None = None) -> Path:
    """The whole episode's skill segments over time (a new one at every beta_t = 1), and a frame wherever
    the skill changes (the first step only, for a method without skills), replayed in the simulator from
    its seed and actions."""
    spans = segments(result.skills, result.betas) if result.skills else [(0, result.steps, -1)]
    changes = {t for t in range(len(result.actions)) if t == 0 or (result.skills and
                                                                  result.skills[t] != result.skills[t - 1])}
    last = max(changes, default=0)
    env = Episode(result.level, max_steps)
    env.reset(result.seed)
    pictures = []
    for t, a in enumerate(result.actions):
        if t in changes:
            pictures.append((t, env.frame(16), f"skill {result.skills[t]}" if result.skills else "BC"))
        if t >= last:
            break
        env.step(a)
    env.close()
    timeline = (f"{short(result.level)} seed {result.seed}", result.actions,
                [(s, e, f"skill {k}" if k >= 0 else "no skills") for s, e, k in spans])
    outcome = "success" if result.success else ("truncated" if result.truncated else "failure")
    return plot_episode(timeline, pictures, path,
                        f"{result.method}, {short(result.level)}: \"{result.mission}\" ({outcome}, {result.steps} steps)")


def pick_episode(results: list[EpisodeResult]) -> EpisodeResult:
    """A telling episode: a success that used several skills, else any success, else the first."""
    def score(r):
        return (r.success, len(set(r.skills)) > 1, -abs(r.steps - 40))
    return max(results, key=score)


def write_report(results: list[EpisodeResult], levels: list[str], out: Path, note: str = "",
                 max_steps: int | None = None, pictures: bool = True) -> dict:
    """table.md, table.csv, episodes.jsonl and, with `pictures`, success.png and, per method with skills,
    episode_<m>.png and transitions_<m>.png. Returns the rows and the paths."""
    out.mkdir(parents=True, exist_ok=True)
    rows = summarise(results, levels)
    (out / "table.md").write_text(markdown_table(rows, levels, note) + "\n")
    paths = [out / "table.md", write_table_csv(rows, levels, out / "table.csv"), write_jsonl(results, out / "episodes.jsonl")]
    if not pictures:
        return {"rows": rows, "paths": paths}
    paths.append(plot_success(rows, levels, out / "success.png"))
    for method in dict.fromkeys(r.method for r in results):
        mine = [r for r in results if r.method == method]
        safe = file_name(method)
        paths.append(episode_picture(pick_episode(mine), out / f"episode_{safe}.png", max_steps))
        if any(r.skills for r in mine):
            used = sorted({k for r in mine for k in r.skills})
            paths.append(plot_transitions(transitions(mine), used, out / f"transitions_{safe}.png",
                                          f"{method}: skill transitions over {len(mine)} evaluation episodes"))
    return {"rows": rows, "paths": paths}
