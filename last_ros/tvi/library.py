"""A skill library a person can read: what each kept skill of a checkpoint does on the demonstrations.

ROS-free. q decodes every demonstration under the constraint (as pruning
does); a segment is a stretch under one skill. For each kept skill: how often
it starts a segment, how long its segments are, the actions it takes, and the
annotations of the steps it covers ("go to the red ball", "open the door"),
counted without their step numbers. q reads the initial segmentation its run
trained with (the expert's subgoals for last-expert-subgoals), and the
annotations are that segmentation's. A method that never saw one (LOVE, the
no-initial-segmentation ablation) is annotated with the stored LLM (`rules`)
pieces all the same, so the effect of language shows.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import torch

from ..agent import Checkpoint
from ..data import load_trajectories
from ..envs import ACTION_NAMES
from ..plots import kind, plot_skill_actions
from .data import Vocabulary, collate, episodes
from .metrics import q_skills


def q_decoded(ckpt: Checkpoint, bags, segmentation: str | None = None, max_episodes: int = 0):
    """(trajectories, q's k_t per step of each, the segmentation read): q decodes every demonstration in
    `bags` under the constraint, as pruning does; `segmentation` is the stored one to read (default: the
    run's own, else rules). Trajectories in a fixed order (bag, episode id)."""
    if not ckpt.method.skills:
        raise ValueError(f"{ckpt.path}: a {ckpt.name} checkpoint has no skills")
    # Under another segmentation than its run's, q would decode inputs it never trained on.
    segmentation = segmentation or (ckpt.method.segmentation if ckpt.method.initial_segmentation else "rules")
    trajs = sorted(load_trajectories(bags, segmentation=segmentation), key=lambda t: t.key)
    if max_episodes:
        trajs = trajs[:max_episodes]
    # What q reads: G, and g where the method trains with the initial segmentation.
    strings = sorted({t.goal for t in trajs} | ({x for t in trajs for x in t.g} if ckpt.method.initial_segmentation
                                                 else set()))
    vocab = Vocabulary(strings, np.stack([ckpt.goals(s).cpu().numpy() for s in strings]))
    eps = episodes(trajs, vocab, ckpt.method.initial_segmentation)
    table = torch.from_numpy(vocab.vectors).to(ckpt.device)
    skills = []
    with torch.no_grad():
        for i in range(0, len(eps), 64):
            chunk = eps[i:i + 64]
            _, k = q_skills(ckpt.models, collate(chunk, table, ckpt.device), ckpt.method)
            skills += [k[j, :len(e)].tolist() for j, e in enumerate(chunk)]
    return trajs, skills, segmentation


def segments(skills: list[int], betas: list[int]) -> list[tuple[int, int, int]]:
    """(start, end, skill) of each stretch under one choice of p (a new one at every beta_t = 1)."""
    starts = [t for t, b in enumerate(betas) if b or t == 0] + [len(skills)]
    return [(s, e, skills[s]) for s, e in zip(starts, starts[1:])]


def q_segments(ks: list[int]) -> list[tuple[int, int, int]]:
    """(start, end, skill) of each stretch of q's decoding under one skill (report.segments, cut where k changes)."""
    return segments(ks, [t == 0 or k != ks[t - 1] for t, k in enumerate(ks)])


def skill_library(checkpoint: str | Path, bags, segmentation: str | None = None, max_episodes: int = 0) -> dict:
    """{"method", "segmentation", "skills": [{skill, segments, share, steps, length_median, length_mean,
    actions (Counter), annotations [(text, share)]}], "episodes", "segments_per_episode"} over the
    demonstrations in `bags`; `segmentation`: the stored one to read (default: the run's own, else rules)."""
    ckpt = Checkpoint(checkpoint)
    trajs, decoded, segmentation = q_decoded(ckpt, bags, segmentation, max_episodes)
    starts, steps, lengths, actions, notes = Counter(), Counter(), defaultdict(list), defaultdict(Counter), \
        defaultdict(Counter)
    for traj, ks in zip(trajs, decoded):
        for t, skill in enumerate(ks):
            steps[skill] += 1
            actions[skill][int(traj.actions[t])] += 1
            notes[skill][kind(traj.g[t])] += 1
        for a, b, skill in q_segments(ks):
            starts[skill] += 1
            lengths[skill].append(b - a)
    total = sum(starts.values()) or 1
    overall = sum(notes.values(), Counter())
    N = sum(overall.values()) or 1
    kept = ckpt.kept or sorted(starts, key=lambda s: -starts[s])
    rows = []
    for s in sorted(kept, key=lambda s: -starts[s]):
        covered = sum(notes[s].values()) or 1
        # The annotation this skill over-represents most (its share here over its share everywhere),
        # among those it covers at least 20 steps of: what tells it apart, where the commonest may not.
        lift = {text: (n / covered) / (overall[text] / N) for text, n in notes[s].items() if n >= 20}
        rows.append({"skill": s, "segments": starts[s], "share": starts[s] / total, "steps": steps[s],
                     "length_median": float(np.median(lengths[s])) if lengths[s] else 0.0,
                     "length_mean": float(np.mean(lengths[s])) if lengths[s] else 0.0, "actions": actions[s],
                     "annotations": [(text, n / covered) for text, n in notes[s].most_common(3)],
                     "distinctive": max(lift.items(), key=lambda kv: kv[1]) if lift else None})
    return {"method": ckpt.name, "segmentation": segmentation, "skills": rows, "episodes": len(trajs),
            "segments_per_episode": total / max(len(trajs), 1)}


def library_markdown(lib: dict) -> str:
    lines = [f"**{lib['method']}**: {len(lib['skills'])} kept skills, {lib['segments_per_episode']:.1f} segments per "
             f"demonstration over {lib['episodes']} demonstrations; annotations of the `{lib['segmentation']}` "
             "segmentation.", "",
             "| skill | segments | share | median length | actions (most used) | annotations it covers most | "
             "most over-represented |", "|---|---|---|---|---|---|---|"]
    for r in lib["skills"]:
        n = sum(r["actions"].values()) or 1
        acts = ", ".join(f"{ACTION_NAMES[a]} {c / n:.0%}" for a, c in r["actions"].most_common(3))
        notes = "; ".join(f"\"{text}\" {share:.0%}" for text, share in r["annotations"])
        odd = f"\"{r['distinctive'][0]}\" x{r['distinctive'][1]:.1f}" if r["distinctive"] else ""
        lines.append(f"| {r['skill']} | {r['segments']} | {r['share']:.0%} | {r['length_median']:g} | {acts} | {notes} "
                     f"| {odd} |")
    return "\n".join(lines)


def skill_labels(lib: dict) -> dict[int, str]:
    """Each kept skill's name: the annotation it over-represents most, else the one it covers most."""
    return {r["skill"]: (r["distinctive"] or r["annotations"][0] if r["annotations"] else ("",))[0]
            for r in lib["skills"]}


LABELS = "skill_labels"  # a checkpoint's key: {kept skill: its name}, stored at training and export


def with_labels(state: dict, path: str | Path, bags, segmentation: str | None = None) -> dict:
    """`state`, the checkpoint loaded from `path`, with the name of each kept skill (skill_labels of its
    library over the demonstrations in `bags`, which it trained on). A checkpoint that holds names keeps
    them, and one without skills gets none: both come back as they are."""
    if LABELS in state or not state.get("kept_skills"):
        return state
    return {**state, LABELS: skill_labels(skill_library(path, bags, segmentation))}


def label_checkpoint(path: str | Path, bags, segmentation: str | None = None) -> dict[int, str]:
    """Store the names of with_labels in the checkpoint at `path` (a file, or a folder's checkpoint.pt), so
    that films and tables name the skills without the training data; returns them."""
    from ..models.checkpoint import checkpoint_file, load_checkpoint, save_checkpoint

    state = load_checkpoint(path)
    named = with_labels(state, path, bags, segmentation)
    if named is not state:
        save_checkpoint(checkpoint_file(path), named)
    return named.get(LABELS, {})


def library_picture(lib: dict, path: str | Path) -> Path:
    """plot_skill_actions of the kept skills, each titled with the annotation it covers most."""
    per_skill = {r["skill"]: r["actions"] for r in lib["skills"]}
    titles = skill_labels(lib)
    return plot_skill_actions(per_skill, path, top=12, titles=titles,
                              title=f"{lib['method']}: actions under each kept skill, and the annotation it "
                                    "over-represents most")
