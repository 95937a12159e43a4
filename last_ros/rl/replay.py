"""What online RL replays (ROS-free): whole episodes (`--tune all`, Replay), or single transitions with the
frozen trunk's state and the prior's choices stored (`--tune heads`, Transitions), and the padded batch of
episodes that the causal networks read."""

from __future__ import annotations

import torch

from ..contract import IMAGE_SHAPE


class Replay:
    """Whole episodes, up to `capacity` steps (the oldest go first): what the causal networks replay."""

    def __init__(self, capacity: int):
        self.capacity, self.episodes, self.steps = capacity, [], 0

    def add(self, episode: dict) -> None:
        self.episodes.append(episode)
        self.steps += len(episode["actions"])
        while self.steps > self.capacity and len(self.episodes) > 1:
            self.steps -= len(self.episodes.pop(0)["actions"])

    def sample(self, n: int, generator: torch.Generator, by_length: bool = False) -> list[dict]:
        """`n` episodes drawn uniformly, or in proportion to their steps (`by_length`: one span of each is
        replayed, and each stored step is then as likely to be in the batch as SAC's uniform sampling makes it)."""
        if by_length:
            weights = torch.tensor([len(e["actions"]) for e in self.episodes], dtype=torch.float)
            idx = torch.multinomial(weights, n, replacement=True, generator=generator).tolist()
        else:
            idx = torch.randint(len(self.episodes), (n,), generator=generator).tolist()
        return [self.episodes[i] for i in idx]

    def state(self) -> dict:
        return {"capacity": self.capacity, "episodes": self.episodes}

    @classmethod
    def from_state(cls, state: dict) -> "Replay":
        r = cls(state["capacity"])
        for e in state["episodes"]:
            r.add(e)
        return r


def episode_record(result, goal: torch.Tensor) -> dict:
    """A collected episode (evaluate.rollout's EpisodeResult with its trace) as the replay stores it."""
    t = result.trace
    return {"images": torch.as_tensor(t["images"], dtype=torch.uint8), "directions": torch.as_tensor(t["directions"]),
            "actions": torch.tensor(result.actions), "skills": torch.tensor(result.skills),
            "rewards": torch.as_tensor(t["rewards"]), "terminated": bool(t["terminated"]), "goal": goal.cpu(),
            "cut": bool(t.get("cut"))}  # ended by the budget: replayed as a time limit


def collate_episodes(eps: list[dict], K: int, device) -> dict:
    """A padded batch over T+1 steps (the last observation of each episode included, to bootstrap from):
    images, directions, actions (a_t; 0 past the end), k (B, T+1) executed skills, rewards (B, T), mask
    (B, T) real steps, last (B,) index of each final observation, terminated (B,), G."""
    B, T = len(eps), max(len(e["actions"]) for e in eps)
    images = torch.zeros(B, T + 1, *IMAGE_SHAPE, dtype=torch.long)
    directions, actions, k = (torch.zeros(B, T + 1, dtype=torch.long) for _ in range(3))
    rewards, mask = torch.zeros(B, T), torch.zeros(B, T, dtype=torch.bool)
    for i, e in enumerate(eps):
        n = len(e["actions"])
        images[i, :n + 1], directions[i, :n + 1] = e["images"].long(), e["directions"]
        actions[i, :n], k[i, :n], rewards[i, :n], mask[i, :n] = e["actions"], e["skills"], e["rewards"], True
        k[i, n:] = e["skills"][-1]  # the skill in force when the episode ended
    batch = {"images": images, "directions": directions, "actions": actions, "k": k, "rewards": rewards, "mask": mask,
             "last": torch.tensor([len(e["actions"]) for e in eps]),
             "terminated": torch.tensor([e["terminated"] for e in eps]),
             "G": torch.stack([e["goal"] for e in eps])}
    batch = {n: v.to(device) for n, v in batch.items()}
    batch["net_mask"] = torch.ones(B, T + 1, dtype=torch.bool, device=device)  # causal nets: padding never read
    return batch


def collate_spans(eps: list[dict], span: int, context: int, n_step: int, generator: torch.Generator, K: int,
                  device) -> dict:
    """collate_episodes over one span of `span` steps of each episode (where it starts drawn uniformly),
    cropped to the `context` steps before it that a causal network of that reach reads there and the n_step
    after it that the targets bootstrap from, with only the span's steps in `mask`. The networks then give
    at those steps exactly what they give on the whole episode (and what acting computes), at the cost of
    span + context steps. An episode no longer than `span` is its own span."""
    crops, spans = [], []
    for e in eps:
        n = len(e["actions"])
        start = int(torch.randint(max(n - span, 0) + 1, (1,), generator=generator))
        stop = min(start + span, n)
        first, end = max(start - context, 0), min(stop - 1 + n_step, n)  # rows first .. end, the final observation
        crops.append({"images": e["images"][first:end + 1], "directions": e["directions"][first:end + 1],
                      "actions": e["actions"][first:end], "skills": e["skills"][first:end],
                      "rewards": e["rewards"][first:end], "terminated": e["terminated"] and end == n,
                      "goal": e["goal"]})  # a crop short of the end bootstraps there: never terminated
        spans.append((start - first, stop - first))
    batch = collate_episodes(crops, K, device)
    lo, hi = torch.tensor(spans, device=device).T.unsqueeze(-1)
    steps = torch.arange(batch["mask"].shape[1], device=device)
    batch["mask"] &= (steps >= lo) & (steps < hi)
    return batch


PRIOR_FIELDS = {"prior_beta", "prior_k", "prior_beta_next", "prior_k_next"}  # stored by --tune heads


class Transitions:
    """Single steps with the frozen trunk's state before and after (`--tune heads`), and the frozen prior's
    choices at both: what heads-only updates replay, sampled uniformly as SAC's buffer is. A ring of
    `capacity` steps on the CPU."""

    def __init__(self, capacity: int):
        self.capacity, self.data, self.pos, self.steps = capacity, None, 0, 0

    def add(self, steps: dict) -> None:
        steps = {f: v[-self.capacity:] for f, v in steps.items()}  # more than fit: the newest
        n = len(steps["reward"])
        if self.data is None:
            self.data = {f: torch.zeros(self.capacity, *v.shape[1:], dtype=v.dtype) for f, v in steps.items()}
        idx = (self.pos + torch.arange(n)) % self.capacity
        for f, v in steps.items():
            self.data[f][idx] = v
        self.pos, self.steps = (self.pos + n) % self.capacity, min(self.steps + n, self.capacity)

    def sample(self, n: int, generator: torch.Generator, device) -> dict:
        idx = torch.randint(self.steps, (n,), generator=generator)
        return {f: v[idx].to(device) for f, v in self.data.items()}

    def state(self) -> dict:
        data = {f: v[:self.steps].clone() for f, v in self.data.items()} if self.data else {}
        return {"capacity": self.capacity, "pos": self.pos, "data": data}

    @classmethod
    def from_state(cls, state: dict) -> "Transitions":
        r = cls(state["capacity"])
        if state["data"]:
            r.add(state["data"])
            r.pos = state["pos"]
        return r
