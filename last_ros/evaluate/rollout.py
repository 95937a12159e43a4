"""Step 3, in-process: zero-shot episodes of a checkpoint, a batch of environments at once (ROS-free).

B environments run side by side, each taking the next seed of the level as
soon as its episode ends; one call of the agent (last_ros.agent.Agent, the
test-time hierarchy with its KV cache) steps all of them. The same seeds give
the same episodes as the nodes on the ROS graph (last_ros/evaluate/graph.py).
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field

import numpy as np

from ..contract import IMAGE_SHAPE
from ..envs import Episode


@dataclass
class EpisodeResult:
    """One evaluation episode, as the per-episode JSONL stores it."""

    method: str  # the run's label (checkpoint)
    level: str
    seed: int
    success: bool  # BabyAI pays a reward only on success
    steps: int
    reward: float
    truncated: bool  # the step limit, or (on the graph) no action in time
    mission: str = ""
    actions: list[int] = field(default_factory=list)
    skills: list[int] = field(default_factory=list)  # k_t per step (empty without skills)
    betas: list[int] = field(default_factory=list)  # beta_t per step
    trace: dict | None = field(default=None, repr=False, compare=False)  # run_episodes(trace=True): for replay
    starved: bool = False  # on the graph: truncated because no action came in time (the nodes, not the model)
    bag: str = ""  # on the graph: the bag file that holds it, and the recorder's episode id there, for
    episode_id: int = -1  # `last-video <bag> --episodes <id>`

    @property
    def skills_used(self) -> list[int]:
        return sorted(set(self.skills))

    @property
    def switches(self) -> int:
        """Steps after the first where p ended the skill in force (beta_t = 1)."""
        return int(sum(self.betas[1:]))

    def row(self) -> dict:
        row = asdict(self)
        row.pop("trace")
        row["skills_used"], row["switches"] = self.skills_used, self.switches
        return row


def run_in_process(ckpt, level: str, seeds, label: str = "", *, max_steps: int | None = None, batch: int = 32,
                   greedy: bool = True, on_episode=None, skills: str = "p", min_steps: int = 0) -> list[EpisodeResult]:
    """Episodes of `ckpt` (an agent.Checkpoint) on `level`, one per seed, in the order of `seeds`.

    `skills` is p's own choice ("p") or a skill probe (agent.hierarchy); `min_steps` makes p's skills last
    (agent.hierarchy.HighLevel). `on_episode(result)` is called as each one ends (progress)."""
    return run_levels(ckpt, {level: seeds}, label, max_steps=max_steps, batch=batch, greedy=greedy,
                      on_episode=on_episode, skills=skills, min_steps=min_steps)


def run_levels(ckpt, seeds: dict, label: str = "", *, max_steps: int | None = None, batch: int = 32,
               greedy: bool = True, on_episode=None, skills: str = "p", min_steps: int = 0) -> list[EpisodeResult]:
    """run_in_process over several levels at once, `seeds` {level: seeds}: one batch of environments
    takes the episodes of every level, the levels with the longest step limits first, so that the slots
    left idle beside the last long episodes are few (each level on its own leaves that tail once per
    level, beside its longest failures). The same episodes, returned in the order of `seeds`."""
    jobs = [(lv, int(s)) for lv, ss in seeds.items() for s in ss]
    limits = {lv: step_limit(lv, max_steps) for lv in seeds} if len(seeds) > 1 else {lv: 0 for lv in seeds}
    order = sorted(range(len(jobs)), key=lambda j: -limits[jobs[j][0]])  # stable: seed order within a level
    agent = ckpt.agent(max(1, min(batch, len(jobs))), greedy, skills=skills, min_steps=min_steps)
    played = run_episodes(agent, [jobs[j] for j in order], label or ckpt.name, max_steps=max_steps,
                          on_episode=on_episode)
    return [r for _, r in sorted(zip(order, played), key=lambda pair: pair[0])]


def step_limit(level: str, max_steps: int | None = None) -> int:
    """The step limit of `level`'s episodes (`max_steps`, or the level's own after a reset)."""
    episode = Episode(level, max_steps)
    try:
        episode.reset(0)
        return int(episode.env.unwrapped.max_steps)
    finally:
        episode.close()


def run_episodes(agent, jobs, label: str, *, max_steps: int | None = None, on_episode=None,
                 trace: bool = False, make_env=None, budget: int | None = None) -> list[EpisodeResult]:
    """Episodes of an agent.Agent (as many at once as its batch), one per job (level, seed), in order.

    With `trace`, each result also keeps what the RL learner replays: `trace` = {"images" (T+1, 7, 7, 3),
    "directions" (T+1,), "rewards" (T,), "terminated", "cut" (ended by `budget`)}, the final observation
    included. `make_env(level)` replaces envs.Episode(level, max_steps) (any object with its reset, step,
    last and close).

    `budget` caps the environment steps of all episodes together (last-rl's budget and evaluation grid):
    when it is spent, the episodes still running end there, truncated as by a time limit, and the jobs
    not begun are left out of the results."""
    jobs = list(jobs)
    B = agent.batch
    envs: list[dict] = [{} for _ in range(B)]  # slot i's environment of each level it has played
    queue = list(enumerate(jobs))
    running: list[dict | None] = [None] * B
    results: dict[int, EpisodeResult] = {}
    blank = np.zeros(IMAGE_SHAPE, np.uint8)

    def env(i):
        return envs[i][running[i]["level"]]

    def start(i):
        index, (level, seed) = queue.pop(0)
        if level not in envs[i]:
            envs[i][level] = (make_env or (lambda lv: Episode(lv, max_steps)))(level)
        first = envs[i][level].reset(seed)
        agent.reset(i, first.mission, seed)
        running[i] = {"index": index, "level": level, "seed": seed, "mission": first.mission, "actions": [],
                      "skills": [], "betas": [], "views": [first], "rewards": []}

    def finish(run, step, cut=False):
        res = EpisodeResult(label, run["level"], run["seed"], bool(step.terminated and step.reward > 0), step.step,
                            float(step.reward), bool(step.truncated), run["mission"], run["actions"],
                            run["skills"], run["betas"])
        if trace:
            res.trace = {"images": np.stack([v.image for v in run["views"]]),
                         "directions": np.array([v.direction for v in run["views"]], np.int64),
                         "rewards": np.array(run["rewards"], np.float32), "terminated": bool(step.terminated),
                         "cut": cut}  # ended by the budget, not by the level
        results[run["index"]] = res
        if on_episode is not None:
            on_episode(res)

    left = budget if budget is not None else float("inf")
    while (queue and left > 0) or any(running):
        for i in range(B):
            if running[i] is None and queue and left > 0:
                start(i)
        # Idle slots (no jobs left) step on a blank view; their outputs are dropped.
        images = np.stack([env(i).last.image if running[i] else blank for i in range(B)])
        directions = [env(i).last.direction if running[i] else 0 for i in range(B)]
        actions, choice = agent.step(images, directions)
        actions = actions.tolist()
        ks = choice.k.tolist() if choice is not None else None
        betas = choice.beta.tolist() if choice is not None else None
        for i in range(B):
            run = running[i]
            if run is None:
                continue
            if left <= 0:  # spent by the slots stepped before this one: its episode ends where it is
                if run["actions"]:  # (one begun at this step has taken none: its seed is left out)
                    finish(run, dataclasses.replace(env(i).last, truncated=True), cut=True)
                running[i] = None
                continue
            run["actions"].append(actions[i])
            if ks is not None:
                run["skills"].append(ks[i])
                run["betas"].append(int(betas[i]))
            step = env(i).step(actions[i])
            left -= 1
            cut = left <= 0 and not step.done
            if cut:  # the budget is spent: a time limit for this episode
                step = dataclasses.replace(step, truncated=True)
            if trace:
                run["views"].append(step)
                run["rewards"].append(step.reward)
            if step.done:
                running[i] = None
                finish(run, step, cut)
    for per_level in envs:
        for episode in per_level.values():
            episode.close()
    return [results[i] for i in range(len(jobs)) if i in results]


def in_process_workers(workers: int, episodes: int) -> int:
    """Processes for an in-process evaluation: `workers`, or with 0 one per core where each has at least
    EPISODES_PER_WORKER episodes to play (a process costs seconds to start: a small run stays in one)."""
    import os

    if workers:
        return workers
    return max(1, min(os.cpu_count() or 1, episodes // EPISODES_PER_WORKER))


EPISODES_PER_WORKER = 100


def run_shards(runs: list[dict], seeds: dict, workers: int, threads: int = 1, on_results=None) -> list[EpisodeResult]:
    """run_levels for each of `runs` (its keyword arguments, "checkpoint" an agent.Checkpoint and "window"
    the span it was loaded with), in `workers` processes side by side: each run's episodes are dealt out
    in turn (seed i of each level to shard i % workers), so every process gets a like share of the long
    levels, and each process loads the checkpoint again from its file. Every episode is what run_levels
    plays in one process; the results come back run by run, each in the order of `seeds`.
    `on_results(results)` is called as each shard ends (progress)."""
    plays = [((str(run["checkpoint"].path), run["checkpoint"].device, run.get("window")),
              {k: v for k, v in run.items() if k not in ("checkpoint", "window")}) for run in runs]
    if workers <= 1:  # here, with the checkpoints already loaded
        out = []
        for run, (_, kwargs) in zip(runs, plays):
            results = run_levels(run["checkpoint"], seeds, **kwargs)
            out += results
            if on_results is not None:
                on_results(results)
        return out
    import os
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    shards = [(i, {lv: list(ss)[w::workers] for lv, ss in seeds.items()}) for i in range(len(runs))
              for w in range(workers)]
    played: dict = {}
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_shard_init,
                             initargs=(threads, os.getpid())) as pool:
        futures = {pool.submit(_play, *plays[i], part): i for i, part in shards}
        for future in as_completed(futures):
            results = future.result()
            for r in results:
                played[(futures[future], r.level, r.seed)] = r
            if on_results is not None:
                on_results(results)
    return [played[(i, lv, int(s))] for i in range(len(runs)) for lv, ss in seeds.items() for s in ss]


_CHECKPOINTS: dict = {}  # a shard process's checkpoints, loaded once


def _shard_init(threads: int, parent: int) -> None:
    import os

    import torch

    from ..nodes.processes import on_parent_gone

    torch.set_num_threads(max(1, threads))
    on_parent_gone(parent, lambda: os._exit(1))  # a killed last-eval left its shards playing on


def _play(key: tuple, kwargs: dict, seeds: dict) -> list[EpisodeResult]:
    """A shard: run_levels with the checkpoint `key` = (path, device, window), loaded once per process."""
    from ..agent import Checkpoint

    if key not in _CHECKPOINTS:
        _CHECKPOINTS[key] = Checkpoint(*key)
    return run_levels(_CHECKPOINTS[key], seeds, **kwargs)
