"""Pictures a person reads: segmentations of demonstrations as coloured spans.

ROS-free; matplotlib with the Agg backend (no display needed).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from .envs import ACTION_NAMES

GLYPHS = ("\u21b6", "\u21b7", "\u2191", "P", "D", "T", "\u2713")  # left, right, forward, pickup, drop, toggle, done


def kind(description: str) -> str:
    """A description without its step counter: 'go to the red ball, step 2' -> 'go to the red ball'."""
    return re.sub(r",?\s*\(?step \d+\)?$", "", description).strip()


def segment_rows(traj, label: str = "") -> tuple[str, list, list]:
    """One row for `plot_segments` from a trajectory's beta_bar and g."""
    starts = [t for t, b in enumerate(traj.beta_bar) if b] + [len(traj.actions)]
    spans = [(s, e, traj.g[s]) for s, e in zip(starts, starts[1:])]
    return label, list(traj.actions), spans


def plot_segments(rows, path: str | Path, title: str = "", max_steps: int = 60) -> Path:
    """Rows of (label, actions, [(start, end, description)]); a colour per description kind.

    Each action is a cell with its glyph; each span a coloured block labelled
    with its description. Long episodes are cut at `max_steps`.
    """
    plt = _pyplot()
    width = min(max_steps, max((len(a) for _, a, _ in rows), default=1))
    fig, ax = plt.subplots(figsize=(max(8, 0.32 * width + 3), 1.1 * len(rows) + 1.2))
    draw_segments(ax, rows, width)
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path, 130)


def draw_segments(ax, rows, width: int) -> None:
    """plot_segments' drawing, into `ax`, `width` steps wide."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    kinds = sorted({kind(d) for _, _, spans in rows for _, _, d in spans})
    # tab20 pairs similar hues: with few kinds, tab10 keeps neighbours apart
    cmap, n = (plt.get_cmap("tab10"), 10) if len(kinds) <= 10 else (plt.get_cmap("tab20"), 20)
    colour = {k: cmap(i % n) for i, k in enumerate(kinds)}
    for r, (label, actions, spans) in enumerate(rows):
        y = len(rows) - 1 - r
        for s, e, desc in spans:
            if s >= width:
                break
            e = min(e, width)
            ax.add_patch(Rectangle((s, y + 0.05), e - s, 0.5, facecolor=colour[kind(desc)], edgecolor="black", lw=0.8))
            if e - s >= 2:
                ax.text(s + 0.1, y + 0.62, desc if len(desc) <= 7 * (e - s) else desc[:7 * (e - s) - 1] + "\u2026",
                        fontsize=6.5, va="bottom")
        for t, a in enumerate(actions[:width]):
            ax.text(t + 0.5, y + 0.3, GLYPHS[a], ha="center", va="center", fontsize=8)
        more = f" (+{len(actions) - width} more)" if len(actions) > width else ""
        ax.text(-0.3, y + 0.3, f"{label}{more}", ha="right", va="center", fontsize=8)
    ax.set_xlim(-0.2, width + 0.2)
    ax.set_ylim(-0.2, len(rows) + 0.1)
    ax.set_yticks([])
    ax.set_xlabel("step   (\u21b6 left, \u21b7 right, \u2191 forward, P pick up, D drop, T toggle, \u2713 done)")
    for side in ("top", "right", "left"):
        ax.spines[side].set_visible(False)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path, dpi: int = 120, layout: bool = True) -> Path:
    import matplotlib.pyplot as plt

    if layout:
        fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_skill_actions(skill_actions: dict, path: str | Path, top: int = 8, titles: dict | None = None,
                       title: str = "actions taken under each frequent skill (validation, skills from q)") -> Path:
    """For each frequent skill, the share of each action it takes (the paper's App. pie charts, as bars);
    `titles` adds a line under a skill's name (the annotation it covers most, say)."""
    plt = _pyplot()
    skills = sorted(skill_actions, key=lambda s: -sum(skill_actions[s].values()))[:top]
    cols = min(4, max(1, len(skills)))
    rows = max(1, -(-len(skills) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, s in zip(axes.flat, skills):
        counts = skill_actions[s]
        total = sum(counts.values())
        ax.axis("on")
        ax.bar(range(len(ACTION_NAMES)), [counts.get(a, 0) / total for a in range(len(ACTION_NAMES))],
               color=[f"C{a}" for a in range(len(ACTION_NAMES))])
        ax.set_xticks(range(len(ACTION_NAMES)), ACTION_NAMES, rotation=45, fontsize=7)
        ax.set_ylim(0, 1)
        extra = (titles or {}).get(s, "")
        ax.set_title(f"skill {s}: {total} steps" + (f"\n\"{extra[:34]}\"" if extra else ""), fontsize=9)
    fig.suptitle(title, fontsize=10, wrap=True)  # one skill's narrow figure must not clip it
    return _save(fig, path)


def plot_curves(history: list[dict], path: str | Path) -> Path:
    """Learning curves: the loss terms, action accuracy under q and p, segments per trajectory, and
    how often q and p's rollout end a skill."""
    plt = _pyplot()
    epochs = [r["epoch"] for r in history]
    panels = [("loss terms (per step)", [k for k in ("nll", "kl_beta", "kl_k", "ce_beta", "ce_k", "mdl", "love")
                                         if k in history[0]]),
              # without skills (BC) acc_q and acc_p are both pi's accuracy
              ("action accuracy", [k for k in ("acc_q", "acc_p") if k in history[0]]
               if "segments" in history[0] else ["acc_q"]),
              ("segments per trajectory", [k for k in ("segments", "segments_initial") if k in history[0]]),
              ("beta = 1 per step", [k for k in ("switch_q", "switch_p") if k in history[0]])]
    panels = [(t, ks) for t, ks in panels if ks]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    for ax, (title, keys) in zip(axes[0], panels):
        for k in keys:
            ax.plot(epochs, [r[k] for r in history], label=k, marker="." if len(epochs) < 30 else None)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("epoch")
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_episode(timeline: tuple, frames: list[tuple], path: str | Path, title: str = "", row_steps: int = 80,
                 cols: int = 8) -> Path:
    """One whole episode: its skills over time as coloured spans over the actions (plot_segments rows of
    `row_steps` steps each, as many as it takes), and below, frames [(step, rgb image, caption)], one per
    skill segment, `cols` to a row."""

    plt = _pyplot()
    label, actions, spans = timeline
    chunks = [(a, min(a + row_steps, len(actions))) for a in range(0, max(1, len(actions)), row_steps)]
    rows = [(f"{label}, steps {a}-{b - 1}" if len(chunks) > 1 else label, actions[a:b],
             [(max(s, a) - a, min(e, b) - a, d) for s, e, d in spans if e > a and s < b]) for a, b in chunks]
    if len(frames) > 4 * cols:  # a long episode: more, smaller frames to a row
        cols = int(cols * 1.5)
    size = 2.4 * min(1.0, 8 / cols)
    cols = max(1, min(cols, len(frames)))
    frame_rows = math.ceil(len(frames) / cols)
    width = min(row_steps, max(1, len(actions)))
    top = 0.45 * len(rows) + 0.6
    fig = plt.figure(figsize=(max(10, 0.32 * width + 3, 0.96 * size * cols), top + size * frame_rows + 0.4))
    grid = fig.add_gridspec(1 + frame_rows, cols, height_ratios=[top] + [size] * frame_rows)
    draw_segments(fig.add_subplot(grid[0, :]), rows, width)
    for c, (t, image, caption) in enumerate(frames):
        ax = fig.add_subplot(grid[1 + c // cols, c % cols])
        ax.imshow(image)
        ax.set_title(f"step {t}: {caption}", fontsize=8 if size > 2 else 6.5)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.45 / fig.get_figheight()))  # the title above the timeline, not on it
    return _save(fig, path, layout=False)


def plot_transitions(counts, skills: list[int], path: str | Path, title: str = "") -> Path:
    """The skill transition matrix: row k_t-1, column k_t, over every step where p ended a skill
    (beta_t = 1 after the first step); each cell its share of the row, and its count."""
    import numpy as np

    plt = _pyplot()
    n = len(skills)
    m = np.array([[counts.get((a, b), 0) for b in skills] for a in skills], float)
    share = m / np.maximum(m.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(1.0 + 0.6 * max(n, 3), 0.8 + 0.6 * max(n, 3)))
    if not m.any():  # one skill, or p never ended one: say so rather than draw an empty matrix
        ax.text(0.5, 0.5, "no transitions:\np never ended a skill" + (f"\n(one skill kept: {skills[0]})"
                                                                      if n == 1 else ""),
                ha="center", va="center", fontsize=9, transform=ax.transAxes)
        ax.axis("off")
        ax.set_title(title or "skill transitions", fontsize=9, wrap=True)
        return _save(fig, path)
    ax.imshow(share, cmap="Blues", vmin=0, vmax=1)
    for i in range(n):
        for j in range(n):
            if m[i, j]:
                ax.text(j, i, f"{share[i, j]:.0%}\n{int(m[i, j])}", ha="center", va="center", fontsize=7,
                        color="white" if share[i, j] > 0.6 else "black")
    ax.set_xticks(range(n), [str(k) for k in skills], fontsize=8)
    ax.set_yticks(range(n), [str(k) for k in skills], fontsize=8)
    ax.set_xlabel("next skill k_t")
    ax.set_ylabel("skill ended k_t-1")
    ax.set_title(title or "skill transitions", fontsize=9, wrap=True)  # a small matrix must not clip its title
    return _save(fig, path)


def _yerr(cells):
    """matplotlib's (2, n) error bars in points from (rate, low, high) cells: never negative, which
    matplotlib refuses (an interval's rounding can leave a bound a hair past its rate)."""
    import numpy as np

    c = np.array([cell[:3] for cell in cells], dtype=float)
    return np.clip(100 * np.stack([c[:, 0] - c[:, 1], c[:, 2] - c[:, 0]]), 0, None)


def plot_success(rows: list[dict], levels: list[str], path: str | Path, title: str = "") -> Path:
    """Success per level (and the average) per method, with 95% intervals: rows of
    {"method", level: (rate, low, high), ..., "avg": (rate, low, high)}."""
    import numpy as np

    plt = _pyplot()
    cols = levels + ["avg"]
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(cols), 3.4))
    w = 0.8 / max(1, len(rows))
    for r, row in enumerate(rows):
        x = np.arange(len(cols)) + (r - (len(rows) - 1) / 2) * w
        rate = np.array([100 * row[c][0] for c in cols])
        err = _yerr([row[c] for c in cols])
        ax.bar(x, rate, w, yerr=err, capsize=2, label=row["method"])
    ax.set_xticks(range(len(cols)), [c.removeprefix("BabyAI-").removesuffix("-v0") for c in cols], fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    ax.set_title(title or "zero-shot success, 95% intervals", fontsize=9)
    return _save(fig, path)


def plot_lambda(rows: list[dict], skills_path: str | Path, success_path: str | Path) -> tuple[Path, Path]:
    """The lambda study: skills kept and segments per demonstration against lambda; and validation and
    zero-shot success against lambda; a line per compression term. rows: {"compression", "lambda", "kept",
    "segments", "segments_initial", "val", "eval": (mean, low, high)}."""
    plt = _pyplot()
    terms = list(dict.fromkeys(r["compression"] for r in rows))
    series = {c: sorted((r for r in rows if r["compression"] == c), key=lambda r: r["lambda"]) for c in terms}
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for i, (c, rs) in enumerate(series.items()):
        x, ls = [r["lambda"] for r in rs], "-" if i == 0 else "--"
        ax.plot(x, [r["kept"] for r in rs], marker="o", ls=ls, color="C0", label=f"skills kept ({c})")
        ax.plot(x, [r["segments"] for r in rs], marker="s", ls=ls, color="C1",
                label=f"segments per demonstration ({c})")
    ax.axhline(rows[0]["segments_initial"], ls=":", color="grey", label="the initial segmentation's pieces")
    ax.set_xscale("log")
    ax.set_xlabel("lambda")
    ax.legend(fontsize=7)
    ax.set_title("LAST: skills and segments against lambda (paper: 4-5, 9-11, 15-20 skills)", fontsize=8)
    a = _save(fig, skills_path)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for i, (c, rs) in enumerate(series.items()):
        x, ls, ev = [r["lambda"] for r in rs], "-" if i == 0 else "--", [r["eval"] for r in rs]
        ax.plot(x, [100 * r["val"] for r in rs], marker="o", ls=ls, color="C0", label=f"validation ({c})")
        ax.errorbar(x, [100 * e[0] for e in ev], yerr=_yerr(ev),
                    marker="s", ls=ls, color="C1", capsize=3, label=f"zero-shot average, 95% ({c})")
    ax.set_xscale("log")
    ax.set_xlabel("lambda")
    ax.set_ylabel("success (%)")
    ax.legend(fontsize=7)
    ax.set_title("LAST: success against lambda", fontsize=9)
    return a, _save(fig, success_path)


def plot_rl_curves(curves: dict, path: str | Path, title: str = "") -> Path:
    """Held-out success against environment steps, a line per label: {label: [{"steps", "success"}, ...]};
    points that also carry "low" and "high" (an interval over seeds) draw a band."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for label, curve in curves.items():
        x = [c["steps"] for c in curve]
        line, = ax.plot(x, [100 * c["success"] for c in curve], marker=".", label=label)
        if curve and "low" in curve[0]:
            ax.fill_between(x, [100 * c["low"] for c in curve], [100 * c["high"] for c in curve],
                            color=line.get_color(), alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("held-out success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title(title or "online RL", fontsize=9)
    return _save(fig, path)


def plot_skill_events(summary: dict, path: str | Path, title: str = "") -> Path:
    """Steerability (evaluate/steer.py) as a picture: per kept skill (rows), the share of its forced rollouts
    that led first to each event kind (columns). A steerable library has rows that differ."""
    plt = _pyplot()
    rows = summary["skills"]
    kinds = sorted({k for r in rows for k in r["kinds"]}, key=lambda k: (k == "none", k))
    share = [[r["kinds"].get(k, 0) / max(r["rollouts"], 1) for k in kinds] for r in rows]
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(kinds), 1.2 + 0.42 * len(rows)))
    ax.imshow(share, cmap="Blues", vmin=0, vmax=1, aspect="auto")
    ax.set_xticks(range(len(kinds)), kinds, rotation=35, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), [f"skill {r['skill']}" for r in rows], fontsize=8)
    for i, line in enumerate(share):
        for j, v in enumerate(line):
            if v >= 0.01:
                ax.text(j, i, f"{v:.0%}", ha="center", va="center", fontsize=7, color="white" if v > 0.5 else "black")
    ax.set_title(title or f"first event within H = {summary['horizon']} steps, per forced skill "
                          f"(NMI {summary['nmi_kind']:.3f})", fontsize=9)
    return _save(fig, path)
