"""Results over training seeds and evaluation episodes: bootstrap intervals, the paired difference, tables.

ROS-free. A method is a set of runs (training seeds); a run's evaluation is
its episodes per level. The figure is the five-level average success. Its
interval is a hierarchical bootstrap: each replicate draws training seeds
with replacement, and evaluation episodes (by their index in each level's
seed block) with replacement; the interval is the 2.5th to 97.5th percentile.
The paired difference of two methods draws the same episodes for both (the
same level and seed) and each method's seeds on their own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .report import PAPER, PAPER_LEVELS, short, wilson


@dataclass
class MethodResult:
    """One method's evaluation: successes[s][level] is a 0/1 array per episode index, per training seed s."""

    name: str
    successes: list[dict]

    @property
    def seeds(self) -> int:
        return len(self.successes)


def _replicates(m: MethodResult, levels, draws: int, rng, episode_idx=None, seeds=None):
    """(draws, L) per-level means of bootstrap replicates; episode_idx[level] (draws, n) and seeds (draws, S)
    shared if given."""
    out = np.zeros((draws, len(levels)))
    seeds = seeds if seeds is not None else rng.integers(0, m.seeds, size=(draws, m.seeds))
    for j, lv in enumerate(levels):
        stack = np.stack([s[lv] for s in m.successes])  # (S, n)
        idx = episode_idx[lv] if episode_idx is not None else rng.integers(0, stack.shape[1], (draws, stack.shape[1]))
        # replicate r: the mean over its drawn seeds and its drawn episodes, (draws, S, n) -> (draws,)
        out[:, j] = stack[seeds[:, :, None], idx[:, None, :]].mean((1, 2))
    return out


def summarise(m: MethodResult, levels, draws: int = 2000, seed: int = 0) -> dict:
    """{level: (mean, low, high), "avg": (mean, low, high)} over seeds and episodes.

    A percentile bootstrap collapses where every episode has the same outcome (all failures: [0, 0]);
    each bound is therefore the wider of the bootstrap's and Wilson's over the pooled episodes (for the
    average, the levels' Wilson half-widths added in quadrature, as last-eval's table does)."""
    rng = np.random.default_rng(seed)
    reps = _replicates(m, levels, draws, rng)
    point = [float(np.mean([s[lv].mean() for s in m.successes])) for lv in levels]
    out, below, above = {}, [], []
    for j, lv in enumerate(levels):
        pooled = np.concatenate([s[lv] for s in m.successes])
        _, w_lo, w_hi = wilson(int(pooled.sum()), len(pooled))
        lo, hi = np.percentile(reps[:, j], [2.5, 97.5])
        out[lv] = (point[j], min(lo, w_lo), max(hi, w_hi))
        below.append(point[j] - w_lo)
        above.append(w_hi - point[j])
    mean = float(np.mean(point))
    lo, hi = np.percentile(reps.mean(1), [2.5, 97.5])
    L = len(levels)
    out["avg"] = (mean, max(0.0, min(lo, mean - np.sqrt(np.sum(np.square(below))) / L)),
                  min(1.0, max(hi, mean + np.sqrt(np.sum(np.square(above))) / L)))
    return out


def paired_difference(a: MethodResult, b: MethodResult, levels, draws: int = 2000, seed: int = 0,
                      same_seeds: bool = False) -> dict:
    """a - b per level and on the average: (mean, low, high), the same episodes drawn for both. With
    `same_seeds` a's seed i and b's seed i are one run (an RL run at its start and at its end), drawn together."""
    rng = np.random.default_rng(seed)
    n = {lv: len(a.successes[0][lv]) for lv in levels}
    idx = {lv: rng.integers(0, n[lv], (draws, n[lv])) for lv in levels}
    both = rng.integers(0, a.seeds, size=(draws, a.seeds)) if same_seeds else None
    ra, rb = _replicates(a, levels, draws, rng, idx, both), _replicates(b, levels, draws, rng, idx, both)
    diff = ra - rb
    pa = [np.mean([s[lv].mean() for s in a.successes]) for lv in levels]
    pb = [np.mean([s[lv].mean() for s in b.successes]) for lv in levels]
    out = {lv: (pa[j] - pb[j], *np.percentile(diff[:, j], [2.5, 97.5])) for j, lv in enumerate(levels)}
    out["avg"] = (float(np.mean(pa) - np.mean(pb)), *np.percentile(diff.mean(1), [2.5, 97.5]))
    return out


def cell(c, sign: bool = False, digits: int = 0) -> str:
    fmt = f"{{:{'+' if sign else ''}.{digits}f}}"
    return f"{fmt.format(100 * c[0])} [{fmt.format(100 * c[1])}, {fmt.format(100 * c[2])}]"


def table1(rows: list[tuple[str, int, dict]], levels) -> str:
    """Markdown: the paper's rows, then (name, seeds, summary) rows of ours."""
    paper = list(levels) == list(PAPER_LEVELS)
    lines = ["| model | seeds | " + " | ".join(short(lv) for lv in levels) + " | avg |",
             "|---|---|" + "---|" * (len(levels) + 1)]
    if paper:
        lines += [f"| {name} (paper) | | " + " | ".join(str(v) for v in vals) + " |" for name, vals in PAPER.items()]
    for name, seeds, summary in rows:
        lines.append(f"| **{name}** | {seeds} | " + " | ".join(cell(summary[c]) for c in [*levels, "avg"]) + " |")
    return "\n".join(lines)


def from_rows(name: str, per_seed_rows: list[list[dict]], levels) -> MethodResult:
    """A MethodResult from each seed's episodes.jsonl rows (ordered by seed within each level)."""
    successes = []
    for rows in per_seed_rows:
        by = {lv: sorted((r for r in rows if r["level"] == lv), key=lambda r: r["seed"]) for lv in levels}
        successes.append({lv: np.array([float(r["success"]) for r in by[lv]]) for lv in levels})
    return MethodResult(name, successes)


def paired_table(rows: list[dict], labels: list[str], levels) -> str:
    """Markdown: each checkpoint after the first against the first, on the same episodes (level and seed),
    per level and on the average. One training seed each: the intervals are over episodes."""
    runs = {label: from_rows(label, [[r for r in rows if r["method"] == label]], levels) for label in labels}
    base = runs[labels[0]]
    lines = [f"| checkpoint - {labels[0]}, paired | " + " | ".join(short(lv) for lv in levels) + " | avg |",
             "|---|" + "---|" * (len(levels) + 1)]
    for label in labels[1:]:
        diff = paired_difference(runs[label], base, levels)
        lines.append(f"| {label} | " + " | ".join(cell(diff[c], sign=True, digits=1) for c in [*levels, "avg"]) + " |")
    return "\n".join(lines)


def probe_table(rows: list[dict], levels) -> str:
    """Markdown: per checkpoint, each skill probe's success (last-eval --skills) beside the paired difference
    with p's own choices on the same episodes ("<label> [p]" against "<label> [probe]"). One training seed:
    the intervals are over episodes. "fixed, best" is the best single kept skill, chosen on these episodes,
    so it is an upper bound, not an estimate."""
    groups: dict[str, dict[str, MethodResult]] = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        label, _, probe = method.rpartition(" [")
        if label and probe.endswith("]"):
            groups.setdefault(label, {})[probe[:-1]] = from_rows(method, [[r for r in rows if r["method"] == method]],
                                                                 levels)
    lines = ["| checkpoint | skills | success | - p's own choice, paired |", "|---|---|---|---|"]
    for label, probes in groups.items():
        base = probes.get("p")
        fixed = {name: m for name, m in probes.items() if name.startswith("fixed ")}
        if fixed:
            best = max(fixed, key=lambda name: np.mean([fixed[name].successes[0][lv].mean() for lv in levels]))
            probes = {**probes, f"fixed, best ({best.split()[1]})": fixed[best]}
        for name, m in probes.items():
            diff = cell(paired_difference(m, base, levels)["avg"], sign=True) if base is not None and name != "p" else ""
            lines.append(f"| {label} | {name} | {cell(summarise(m, levels)['avg'])} | {diff} |")
    return "\n".join(lines)
