"""Steerability of a skill library: does choosing a skill commit the agent to something? (ROS-free)

A high level (p, or RL) has a lever only if the skill it picks changes what
the agent then does. This measures that directly:

1. Start states are the steps where q starts a segment in held-out
   demonstrations (validation levels), restored by replaying each one's
   level, seed and actions. pi's context up to there is the demonstration
   itself under q's skills, what pi was trained on.
2. From each start state every kept skill k is forced for up to H steps
   (greedy pi, beta = 1 at the start, k held), and the first subgoal event
   the simulator shows is recorded (envs/events.py: picked up, dropped,
   opened a door, came to face an object), or none within H.
3. Per skill: its events, its dominant event kind and that kind's share, and
   how many steps it runs to its event. For the library: the normalised
   mutual information between skill and event kind (2 I(S; E) / (H(S) + H(E)),
   over every (start, skill) pair, each start tried with every skill), and how
   much the outcome depends on the choice: the share of start states where
   two kept skills lead to different event kinds (or different events,
   colour included), take different actions, or leave the agent in a
   different pose (place, heading, what it holds) at their event or after H.

A library is called steerable when at least two kept skills have different
commonest event kinds (no event aside: it is no subtask) and the NMI is at
least STEERABLE_NMI: below that, which skill is chosen tells little about what
happens next. The share of start states where the choice changes the event
grows with the number of kept skills (more to differ); the NMI does not.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np
import torch

from ..envs import Episode
from ..envs.events import EventWatch, event_kind
from ..tvi.library import q_segments
from .video import ReplayMismatch

STEERABLE_NMI = 0.1  # below this, a skill's identity says little about the event it leads to
MIN_HORIZON = 8


@dataclass
class Start:
    """A start state: step t of a demonstration, where q starts a segment."""

    level: str
    seed: int
    mission: str
    t: int
    actions: list[int]  # the demonstration's actions before t
    skills: list[int]  # q's k for each of those steps
    images: np.ndarray  # (t + 1, 7, 7, 3): the recorded observations up to and including o_t (replay check)
    source: str  # "bag episode N", for errors

    @property
    def key(self) -> tuple:
        return (self.level, self.seed, self.t)


@dataclass
class Rollout:
    """One kept skill forced from one start state."""

    start: int  # index into the starts
    skill: int
    event: str = ""  # the first event, "" if none within the horizon
    steps: int = 0  # steps taken (to the event, inclusive, or until the horizon or the episode's end)
    actions: list[int] = field(default_factory=list)
    end: tuple = ()  # the agent's pose where it ended (EventWatch.pose): at its event or after H steps
    frames: list | None = field(default=None, repr=False)  # filmed rollouts: the start frame, then one per step


def start_states(trajs, decoded, per_level: int, seed: int = 0):
    """(starts, q's median segment length) from demonstrations and q's skills on them (library.q_decoded):
    up to `per_level` segment starts of q per level, drawn with `seed` where there are more (all of them
    otherwise), sorted by level, seed and step."""
    by_level, lengths = defaultdict(list), []
    for traj, ks in zip(trajs, decoded):
        cuts = q_segments(ks)
        lengths += [b - a for a, b, _ in cuts]
        for t, _, _ in cuts:
            by_level[traj.provenance.level].append(Start(
                traj.provenance.level, traj.provenance.seed, traj.goal, t, traj.actions[:t].tolist(), ks[:t],
                traj.images[:t + 1], f"{traj.provenance.bag} episode {traj.provenance.episode_id}"))
    rng = np.random.default_rng(seed)
    starts = []
    for level in sorted(by_level):
        pool = sorted(by_level[level], key=lambda s: s.key)
        if len(pool) > per_level:
            pool = [pool[i] for i in sorted(rng.choice(len(pool), per_level, replace=False))]
        starts += pool
    return starts, float(np.median(lengths)) if lengths else 0.0


INTERACTIONS = ((3,), (4,), (5,))  # pick up, drop, toggle: a macro each, or the subgoals that need them are out of reach


def demo_macros(trajs, decoded, n: int, horizon: int) -> list[tuple[int, ...]]:
    """`n` fixed macros (at least len(INTERACTIONS) + 1), the oracle's reference library (oracle.py): each
    interaction as a step of its own, then the commonest action sequences of q's segments in the
    demonstrations (the first `horizon` actions of a longer one; ties: the shorter, then the smaller). The
    commonest segments are all turns and steps forward, so without the interactions the macros could not pick
    up, drop or open anything, and would fail such levels by construction."""
    counts = Counter()
    for traj, ks in zip(trajs, decoded):
        for t, end, _ in q_segments(ks):
            counts[tuple(int(a) for a in traj.actions[t:min(end, t + horizon)])] += 1
    moves = [m for m, _ in sorted(counts.items(), key=lambda mc: (-mc[1], len(mc[0]), mc[0])) if m not in INTERACTIONS]
    return [*INTERACTIONS, *moves[:max(n, len(INTERACTIONS) + 1) - len(INTERACTIONS)]]


def horizon_for(median_length: float, horizon: int = 0) -> int:
    """H: `horizon` if given, else at least twice q's median segment length and at least MIN_HORIZON."""
    return int(horizon) if horizon else max(MIN_HORIZON, math.ceil(2 * median_length))


@torch.no_grad()
def forced_rollouts(ckpt, starts: list[Start], skills: list[int], horizon: int, *, batch: int = 64,
                    film: set[int] = frozenset(), on_done=None) -> list[Rollout]:
    """Every skill of `skills` forced from every start: len(starts) * len(skills) rollouts, start-major.
    Rollouts of the starts in `film` keep their frames. `on_done(rollout)` as each ends (progress)."""
    jobs = [Rollout(i, k) for i in range(len(starts)) for k in skills]
    B = max(1, min(batch, len(jobs)))
    low = ckpt.low_level(B, greedy=True)
    envs: list[Episode | None] = [None] * B
    slot: list[dict | None] = [None] * B
    queue = list(range(len(jobs)))
    blank = np.zeros_like(starts[0].images[0]) if starts else None

    def begin(i):
        job = jobs[queue.pop(0)]
        s = starts[job.start]
        if envs[i] is None or envs[i].level != s.level:
            if envs[i] is not None:
                envs[i].close()
            envs[i] = Episode(s.level)
        envs[i].reset(s.seed)
        low.reset(i, ckpt.goals(s.mission), s.seed)
        slot[i] = {"job": job, "s": s, "t": 0, "watch": None}

    while queue or any(slot):
        for i in range(B):
            if slot[i] is None and queue:
                begin(i)
        images, directions, ks, betas = [], [], [], []
        for i in range(B):
            run = slot[i]
            if run is None:
                images.append(blank), directions.append(0), ks.append(0), betas.append(False)
                continue
            s, t, view = run["s"], run["t"], envs[i].last
            if t <= s.t and not np.array_equal(view.image, s.images[t]):
                raise ReplayMismatch(f"{s.source} ({s.level} seed {s.seed}): replaying its actions gives another "
                                     f"observation at step {t} than the one recorded")
            forced = t >= s.t
            k = run["job"].skill if forced else s.skills[t]
            beta = t == s.t if forced else (t == 0 or s.skills[t] != s.skills[t - 1])
            images.append(view.image), directions.append(view.direction), ks.append(k), betas.append(beta)
        actions, _ = low.step(np.stack(images), directions, torch.tensor(ks), torch.tensor(betas))
        actions = actions.tolist()
        for i in range(B):
            run = slot[i]
            if run is None:
                continue
            s, job, env = run["s"], run["job"], envs[i]
            if run["t"] < s.t:  # the demonstration's own action: pi only reads the step
                env.step(s.actions[run["t"]])
                run["t"] += 1
                continue
            if run["watch"] is None:
                run["watch"] = EventWatch(env.env)
                if job.start in film:
                    job.frames = [env.frame()]
            step = env.step(actions[i])
            job.actions.append(actions[i])
            job.steps += 1
            job.event = run["watch"].step(actions[i])
            if job.frames is not None:
                job.frames.append(env.frame())
            run["t"] += 1
            if job.event or step.done or job.steps >= horizon:
                job.end = run["watch"].pose()
                slot[i] = None
                if on_done is not None:
                    on_done(job)
    for env in envs:
        if env is not None:
            env.close()
    return jobs


def _entropy(counts) -> float:
    n = sum(counts)
    return -sum(c / n * math.log(c / n) for c in counts if c) if n else 0.0


def nmi(pairs) -> float:
    """Normalised mutual information of (x, y) pairs: 2 I(X; Y) / (H(X) + H(Y)); 0 where both are constant."""
    pairs = list(pairs)
    hx = _entropy(Counter(x for x, _ in pairs).values())
    hy = _entropy(Counter(y for _, y in pairs).values())
    hxy = _entropy(Counter(pairs).values())
    return 2 * (hx + hy - hxy) / (hx + hy) if hx + hy > 0 else 0.0


def summarise(rollouts: list[Rollout], starts: list[Start], skills: list[int], horizon: int) -> dict:
    """The per-skill table and the library's figures (see the module's docstring), plain data for JSON."""
    rows = []
    for k in skills:
        mine = [r for r in rollouts if r.skill == k]
        kinds = Counter(event_kind(r.event) or "none" for r in mine)
        dominant, count = max(kinds.items(), key=lambda kv: (kv[1], kv[0] != "none")) if kinds else ("none", 0)
        events = [kv for kv in kinds.items() if kv[0] != "none"]  # what it leads to when it leads anywhere
        commonest = max(events, key=lambda kv: (kv[1], kv[0]))[0] if events else "none"
        to_event = [r.steps for r in mine if r.event]
        rows.append({"skill": k, "rollouts": len(mine), "dominant": dominant, "dominant_share": count / max(len(mine), 1),
                     "commonest_event": commonest,
                     "kinds": dict(kinds.most_common()), "events": dict(Counter(r.event or "none" for r in mine)
                                                                        .most_common(5)),
                     "none_share": kinds.get("none", 0) / max(len(mine), 1),
                     "steps_median": float(np.median(to_event)) if to_event else None,
                     "steps_mean": float(np.mean(to_event)) if to_event else None})
    per_start = defaultdict(list)
    for r in rollouts:
        per_start[r.start].append(r)
    differs_kind = [len({event_kind(r.event) for r in rs}) > 1 for rs in per_start.values()]
    differs_event = [len({r.event for r in rs}) > 1 for rs in per_start.values()]
    differs_actions = [len({tuple(r.actions) for r in rs}) > 1 for rs in per_start.values()]
    differs_pose = [len({tuple(r.end) for r in rs}) > 1 for rs in per_start.values()]
    levels = defaultdict(list)
    for i, rs in per_start.items():
        levels[starts[i].level].append(len({event_kind(r.event) for r in rs}) > 1)
    nmi_kind = nmi((r.skill, event_kind(r.event)) for r in rollouts)
    nmi_event = nmi((r.skill, r.event) for r in rollouts)
    dominants = {row["commonest_event"] for row in rows}  # "none" is no subtask: it tells no skill apart
    steerable = len(skills) > 1 and len(dominants) > 1 and nmi_kind >= STEERABLE_NMI
    if len(skills) < 2:
        verdict = f"not steerable: {len(skills)} kept skill, nothing to choose between"
    elif len(dominants) == 1:
        verdict = (f"not steerable: every kept skill leads mostly to the same events ({dominants.pop()}); "
                   f"NMI {nmi_kind:.3f}")
    elif not steerable:
        verdict = (f"not steerable: the skills' commonest events differ, but the skill tells little about the "
                   f"event (NMI {nmi_kind:.3f} < {STEERABLE_NMI})")
    else:
        verdict = f"steerable: NMI {nmi_kind:.3f}, {len(dominants)} different commonest event kinds"
    return {"skills": rows, "horizon": horizon, "starts": len(per_start), "rollouts": len(rollouts),
            "levels": {lv: {"starts": len(v), "differs_kind": float(np.mean(v))} for lv, v in sorted(levels.items())},
            "nmi_kind": nmi_kind, "nmi_event": nmi_event,
            "differs_kind": float(np.mean(differs_kind)) if differs_kind else 0.0,
            "differs_event": float(np.mean(differs_event)) if differs_event else 0.0,
            "differs_actions": float(np.mean(differs_actions)) if differs_actions else 0.0,
            "differs_pose": float(np.mean(differs_pose)) if differs_pose else 0.0,
            "steerable": steerable, "verdict": verdict}


def steer_markdown(summary: dict, name: str) -> str:
    s = summary
    lines = [f"**{name}**: {len(s['skills'])} kept skills forced for up to H = {s['horizon']} steps from {s['starts']} "
             f"start states ({s['rollouts']} rollouts). NMI(skill; event kind) {s['nmi_kind']:.3f}, NMI(skill; event) "
             f"{s['nmi_event']:.3f}; the choice changes the event kind at {s['differs_kind']:.0%} of start states "
             f"(the event, colour included, at {s['differs_event']:.0%}); the skills' actions differ at "
             f"{s.get('differs_actions', 0):.0%} and where they leave the agent (place, heading, what it holds) at "
             f"{s.get('differs_pose', 0):.0%}.", "", f"Verdict: {s['verdict']}.", "",
             "| skill | dominant event kind | its share | no event within H | median steps to the event | "
             "commonest events |", "|---|---|---|---|---|---|"]
    for r in s["skills"]:
        events = "; ".join(f"{e} {n / r['rollouts']:.0%}" for e, n in list(r["events"].items())[:3])
        steps = "" if r["steps_median"] is None else f"{r['steps_median']:g}"
        lines.append(f"| {r['skill']} | {r['dominant']} | {r['dominant_share']:.0%} | {r['none_share']:.0%} | {steps} "
                     f"| {events} |")
    lines += ["", "| level | start states | choice changes the event kind |", "|---|---|---|"]
    lines += [f"| {lv.removeprefix('BabyAI-').removesuffix('-v0')} | {v['starts']} | {v['differs_kind']:.0%} |"
              for lv, v in s["levels"].items()]
    return "\n".join(lines)
