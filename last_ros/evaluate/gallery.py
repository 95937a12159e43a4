"""A skill gallery a person can look at: one self-contained HTML page per checkpoint (ROS-free).

One row per kept skill: its steerability figures (evaluate/steer.py), GIFs of
demonstration segments q assigns to it, and GIFs of the same start states with
the skill forced. Every picture is a file beside the page (gifs/), named by
a relative path, so the folder opens from disk anywhere. Everything shown is
chosen by a fixed rule, never by what it shows: the segments are the first of
each level in turn (two steps or more); the forced rollouts start from four
start states spread evenly over the steerability measure's list.
"""

from __future__ import annotations

import html
from pathlib import Path

from ..envs import ACTION_NAMES
from ..tvi.library import q_segments
from .video import annotate, replay_frames, write_video

PER_ROW = 4


def _gif(frames, captions, mission, path: Path, fps: float = 3.0) -> Path:
    return write_video([annotate(f, mission, lines) for f, lines in zip(frames, captions)], path, fps)


def demo_segments(trajs, decoded, skill: int, n: int = PER_ROW) -> list[tuple]:
    """(trajectory, first step, end step) of `n` segments q assigns to `skill`, two steps or more: the first
    one of each level in turn (levels in name order), then the second of each, and so on."""
    per_level: dict[str, list] = {}
    for traj, ks in zip(trajs, decoded):
        for t, end, k in q_segments(ks):
            if k == skill and end - t >= 2:
                per_level.setdefault(traj.provenance.level, []).append((traj, t, end))
    queues = [per_level[lv] for lv in sorted(per_level)]
    out = []
    for i in range(max(map(len, queues), default=0)):
        out += [q[i] for q in queues if i < len(q)]
    return out[:n]


def segment_gif(traj, a: int, b: int, skill: int, path: Path, tile_size: int = 12) -> Path:
    """Steps a..b of a demonstration (the frame after its last action included), replayed and checked."""
    frames = replay_frames(traj, tile_size)[a:b + 1]
    lv = traj.provenance.level.removeprefix("BabyAI-")
    captions = [[f"{lv} seed {traj.provenance.seed}, step {t}" + (f": {ACTION_NAMES[traj.actions[t]]}" if t < b else ""),
                 f"q: skill {skill} (steps {a}-{b - 1})"] for t in range(a, b + 1)]
    return _gif(frames, captions, traj.goal, path)


def rollout_gif(rollout, start, path: Path) -> Path:
    """A forced rollout's filmed frames, each captioned with the step, its action and, last, the event."""
    lv = start.level.removeprefix("BabyAI-")
    captions = []
    for h in range(len(rollout.frames)):
        act = f": {ACTION_NAMES[rollout.actions[h]]}" if h < len(rollout.actions) else ""
        last = h == len(rollout.frames) - 1
        captions.append([f"{lv} seed {start.seed} from step {start.t}, forced step {h}{act}",
                         f"skill {rollout.skill}" + (f" -> {rollout.event or 'no event'}" if last else "")])
    return _gif(rollout.frames, captions, start.mission, path)


def _cell(src: str, caption: str) -> str:
    return (f'<figure><img src="{html.escape(src)}" alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}'
            "</figcaption></figure>")


def write_gallery(out: Path, name: str, summary: dict, segments: dict, rollouts: dict, starts) -> Path:
    """out/index.html and out/gifs/*.gif. `segments[k]`: demo_segments of skill k; `rollouts[k]`: the filmed
    forced rollouts of skill k (with frames)."""
    out.mkdir(parents=True, exist_ok=True)
    gifs = out / "gifs"
    rows = []
    for row in summary["skills"]:
        k = row["skill"]
        cells = []
        for i, (traj, a, b) in enumerate(segments.get(k, [])):
            path = segment_gif(traj, a, b, k, gifs / f"skill{k}_demo{i}.gif")
            cells.append(_cell(f"gifs/{path.name}", f"demonstration: {traj.provenance.level.removeprefix('BabyAI-')} "
                                                    f"seed {traj.provenance.seed}, steps {a}-{b - 1}"))
        forced = []
        for i, r in enumerate(rollouts.get(k, [])):
            path = rollout_gif(r, starts[r.start], gifs / f"skill{k}_forced{i}.gif")
            forced.append(_cell(f"gifs/{path.name}", f"forced from {starts[r.start].level.removeprefix('BabyAI-')} "
                                                     f"seed {starts[r.start].seed} step {starts[r.start].t}: "
                                                     f"{r.event or 'no event'} after {r.steps} steps"))
        events = ", ".join(f"{html.escape(e)} {n / max(row['rollouts'], 1):.0%}" for e, n in list(row["events"].items())[:4])
        steps = "-" if row["steps_median"] is None else f"{row['steps_median']:g}"
        rows.append(f"""<tr><th>skill {k}</th><td class="fig">dominant: <b>{html.escape(row['dominant'])}</b>
 ({row['dominant_share']:.0%})<br>no event within H: {row['none_share']:.0%}<br>median steps to the event: {steps}
 <br>events: {events}</td><td><h3>demonstration segments q assigns to it</h3>
<div class="strip">{''.join(cells) or 'no segment'}</div><h3>forced from the same four start states</h3>
<div class="strip">{''.join(forced) or 'none filmed'}</div></td></tr>""")
    s = summary
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Skill gallery: {html.escape(name)}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; background: #fafafa; color: #222; }}
table {{ border-collapse: collapse; }} th, td {{ border: 1px solid #ccc; padding: 6px; vertical-align: top; }}
td.fig {{ width: 16em; font-size: 0.9em; }} .strip {{ display: flex; gap: 6px; }}
figure {{ margin: 0; width: 210px; }} img {{ width: 210px; image-rendering: pixelated; }}
figcaption {{ font-size: 0.72em; }} h3 {{ font-size: 0.85em; margin: 0.2em 0; }}
</style></head><body>
<h1>Skill gallery: {html.escape(name)}</h1>
<p>{len(s['skills'])} kept skills, each forced for up to H = {s['horizon']} steps from {s['starts']} start states
(q's segment starts in held-out demonstrations). NMI(skill; event kind) {s['nmi_kind']:.3f}; the choice of skill
changes the event kind at {s['differs_kind']:.0%} of start states. <b>{html.escape(s['verdict'])}</b>.</p>
<table><tr><th></th><th>steerability</th><th>what it does</th></tr>
{''.join(rows)}
</table></body></html>
"""
    (out / "index.html").write_text(page)
    return out / "index.html"
