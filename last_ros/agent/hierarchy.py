"""The test-time hierarchy: a checkpoint's p and pi as an agent, one step at a time (ROS-free).

The rules that turn the networks into an agent live here and nowhere else
(paper Sec. 4.2-4.5, Eq. 4 at test time):

    beta_1 = 1                                   the first step chooses a skill
    beta_t ~ p(beta_t | o_:t, a_:t-1, k_:t-1, G)
    k_t ~ p(k_t | o_:t, a_:t-1, k_:t-1, G)  if beta_t = 1, else k_t = k_t-1   (held until p terminates it)
    k_t among the skills kept after pruning      (Sec. 4.3: "use them for online testing")
    a_t ~ pi(a_t | o_:t, k_t, G)

p's inputs are a_t-1 and one-hot k_t-1, with the "none yet" index at the first
step, exactly as training feeds them (models.shift_right, models.previous_skill).
Both nets run with a KV cache (models.KVCache) for B episodes at once, each at
its own step. Greedy by default; sampled choices draw Gumbel noise from a
generator seeded per episode, so the same seeds give the same episodes in one
process or across nodes.

A skill probe (`skills=`) replaces p's skill ids while keeping the rest, to
measure how much of the agent's success the ids carry: "fixed:K"
holds kept skill K for the whole episode (p's beta is ignored), "random"
takes a uniformly random kept skill at each of p's boundaries, "shuffled"
maps p's choice through a permutation of the kept skills drawn per episode.
p is fed the skill in force, as always. Their draws come from a stream of
their own, seeded per episode. `min_steps` makes skills last: p's beta_t = 1 is
ignored until the skill in force has run that many steps (p decides less often).

`HighLevel` (p) and `LowLevel` (pi) run apart in skill_node and policy_node;
`Agent` runs both in one process (last-eval --in-process, the RL). Training's
validation rollout of p is `replay_high_level`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..contract import NUM_ACTIONS
from ..language import shared_encoder
from ..models.checkpoint import CheckpointError, checkpoint_file, load_checkpoint, models_from_checkpoint
from ..models.transformers import KVCache


class Sampler:
    """Argmax, or a Gumbel-max draw with noise from a generator per episode (seeded by its seed)."""

    def __init__(self, batch: int, greedy: bool, stream: int):
        self.greedy, self.stream = greedy, stream
        self.gens = [torch.Generator() for _ in range(batch)]

    def reset(self, i: int, seed: int) -> None:
        # One stream per level of the hierarchy, so p's draws never depend on pi's.
        self.gens[i].manual_seed(int(seed) * 2 + self.stream)

    def pick(self, logits: torch.Tensor) -> torch.Tensor:  # (B, n) -> (B,) long
        if self.greedy:
            return logits.argmax(-1)
        u = torch.stack([torch.rand(logits.shape[1], generator=g) for g in self.gens]).to(logits.device)
        return (logits - torch.log(-torch.log(u.clamp(1e-20, 1.0)))).argmax(-1)


@dataclass
class Choice:
    """p's decision for one step of each episode."""

    beta: torch.Tensor  # (B,) bool: a new skill starts at this step
    k: torch.Tensor  # (B,) long: the skill in force
    k_probs: torch.Tensor  # (B, K) p(k_t | .) over the kept skills (0 elsewhere)
    beta_prob: torch.Tensor  # (B,) p(beta_t = 1 | .)


def _as(x, device, dtype=torch.long) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


SKILL_PROBES = ("p", "fixed", "random", "shuffled")


def check_probe(skills: str, kept) -> str:
    """`skills` if it names a probe that fits the kept skills; ValueError naming it otherwise."""
    mode, _, arg = skills.partition(":")
    if mode not in SKILL_PROBES or (mode == "fixed") != bool(arg):
        raise ValueError(f"skills {skills!r}: expected p, fixed:K, random or shuffled")
    if mode == "fixed" and (not arg.isdigit() or (kept and int(arg) not in kept)):
        raise ValueError(f"skills {skills!r}: K must be one of the kept skills {list(kept)}")
    return skills


class HighLevel:
    """p for B episodes: chooses beta_t and k_t under Eq. 4, with the skill held until beta_t = 1.
    `skills` is "p" or a probe that replaces p's skill ids (see the module's docstring)."""

    def __init__(self, p, kept=None, batch: int = 1, greedy: bool = True, skills: str = "p", min_steps: int = 0):
        self.p = p.eval()
        cfg = p.cfg
        self.K, self.none_action = cfg.K, cfg.n_actions
        self.device = next(p.parameters()).device
        self.allowed = torch.zeros(cfg.K, dtype=torch.bool, device=self.device)
        self.allowed[list(kept) if kept else slice(None)] = True
        self.cache = KVCache(p.trunk, batch, self.device)
        self.k = torch.zeros(batch, dtype=torch.long, device=self.device)
        self.goal = torch.zeros(batch, cfg.lang_dim, device=self.device)
        self.sampler = Sampler(batch, greedy, stream=0)
        self.probe, _, fixed = check_probe(skills, kept).partition(":")
        self.fixed = int(fixed or 0)
        self.kept = self.allowed.nonzero().squeeze(1)  # (n_kept,)
        self.perm = torch.arange(cfg.K, device=self.device).repeat(batch, 1)  # (B, K): "shuffled"'s maps
        self.draws = Sampler(batch, greedy=False, stream=2)  # the probe's own draws, never p's or pi's
        # Skills that last: p's beta_t = 1 is ignored until the skill in force has run min_steps steps.
        self.min_steps = int(min_steps)
        self.ran = torch.zeros(batch, dtype=torch.long, device=self.device)  # steps the skill in force has run

    def reset(self, i: int, goal: torch.Tensor, seed: int = 0) -> None:
        """Episode slot i starts anew with the embedded goal G."""
        self.cache.reset(i)
        self.goal[i] = goal.to(self.device)
        self.sampler.reset(i, seed)
        self.draws.reset(i, seed)
        if self.probe == "shuffled":
            order = torch.randperm(len(self.kept), generator=self.draws.gens[i]).to(self.device)
            self.perm[i, self.kept] = self.kept[order]

    @torch.no_grad()
    def step(self, image, direction, a_prev) -> Choice:
        """image (B, 7, 7, 3), direction (B,), a_prev (B,): the action before this step (-1: none)."""
        image, direction, a_prev = _as(image, self.device), _as(direction, self.device), _as(a_prev, self.device)
        first = self.cache.length == 0
        a_prev = torch.where(first | (a_prev < 0), self.none_action, a_prev)
        k_prev = F.one_hot(torch.where(first, self.K, self.k), self.K + 1).float()  # slot K: no skill yet
        beta_logits, k_logits = self.p.step(self.cache, image, direction, a_prev, k_prev, self.goal)
        k_logits = k_logits.masked_fill(~self.allowed, float("-inf"))
        beta = (self.sampler.pick(beta_logits) == 1) | first  # beta_1 = 1
        if self.min_steps > 1:
            beta = beta & ((self.ran >= self.min_steps) | first)
        k = self.sampler.pick(k_logits)
        if self.probe == "fixed":
            beta, k = first, torch.full_like(k, self.fixed)
        elif self.probe == "random":
            k = self.kept[self.draws.pick(torch.zeros(len(beta), len(self.kept), device=self.device))]
        elif self.probe == "shuffled":
            k = self.perm.gather(1, k[:, None]).squeeze(1)
        self.k = torch.where(beta, k, self.k)
        self.ran = torch.where(beta, 1, self.ran + 1)
        return Choice(beta, self.k.clone(), k_logits.softmax(-1), beta_logits.softmax(-1)[:, 1])


class LowLevel:
    """pi for B episodes: a_t from o_:t, k_t and G (BC: no skill)."""

    def __init__(self, pi, batch: int = 1, greedy: bool = True):
        self.pi = pi.eval()
        cfg = pi.cfg
        self.K, self.skills = cfg.K, pi.use_skills
        self.device = next(pi.parameters()).device
        self.cache = KVCache(pi.trunk, batch, self.device)
        self.goal = torch.zeros(batch, cfg.lang_dim, device=self.device)
        self.sampler = Sampler(batch, greedy, stream=1)

    def reset(self, i: int, goal: torch.Tensor, seed: int = 0) -> None:
        self.cache.reset(i)
        self.goal[i] = goal.to(self.device)
        self.sampler.reset(i, seed)

    def branch(self, source: "LowLevel", n: int) -> None:
        """Episodes 0..n-1 go on from `source`'s episode 0 (its context and goal): copies of one state."""
        self.cache.k[:, :n], self.cache.v[:, :n] = source.cache.k[:, :1], source.cache.v[:, :1]
        self.cache.length[:n] = source.cache.length[0]
        self.goal[:n] = source.goal[0]

    @torch.no_grad()
    def step(self, image, direction, k=None, beta=None) -> tuple[torch.Tensor, torch.Tensor]:
        """-> actions (B,) long, pi(a_t | .) (B, n_actions). `k` (B,): the skill in force; `beta` (B,): it
        begins at this step (what a skill-scoped pi needs)."""
        image, direction = _as(image, self.device), _as(direction, self.device)
        onehot = F.one_hot(_as(k, self.device), self.K).float() if self.skills else None
        beta = None if beta is None else _as(beta, self.device, torch.bool)
        logits = self.pi.step(self.cache, image, direction, self.goal, onehot, beta)
        return self.sampler.pick(logits), logits.softmax(-1)


class Primitive:
    """A low level whose skill k is action k: what a flat policy over actions runs under."""

    def __init__(self, batch: int = 1):
        self.skills, self.batch = True, batch

    def reset(self, i: int, goal: torch.Tensor, seed: int = 0) -> None:
        pass

    def step(self, image, direction, k=None, beta=None) -> tuple[torch.Tensor, torch.Tensor]:
        k = torch.as_tensor(k)
        return k, F.one_hot(k, NUM_ACTIONS).float()


class Macros:
    """A low level whose skill k is a fixed action sequence, played blind from its first step (beta = 1)
    and over again if it is held longer: the look-ahead oracle's reference library (evaluate/oracle.py)."""

    def __init__(self, macros, batch: int = 1):
        self.macros, self.skills = [tuple(int(a) for a in m) for m in macros], True
        self.at = [0] * batch  # steps into the macro in force, per episode

    def reset(self, i: int, goal: torch.Tensor, seed: int = 0) -> None:
        self.at[i] = 0

    def branch(self, source: "Macros", n: int) -> None:
        self.at[:n] = [source.at[0]] * n

    def step(self, image, direction, k=None, beta=None) -> tuple[torch.Tensor, torch.Tensor]:
        actions = []
        for i, (ki, begins) in enumerate(zip(torch.as_tensor(k).tolist(), torch.as_tensor(beta).tolist())):
            self.at[i] = 0 if begins else self.at[i] + 1
            macro = self.macros[ki]
            actions.append(macro[self.at[i] % len(macro)])
        a = torch.tensor(actions)
        return a, F.one_hot(a, NUM_ACTIONS).float()


class Goals:
    """Mission strings -> embedded G: the checkpoint's vocabulary first, the frozen sentence encoder
    (loaded on first need) for goals training never saw, as on the evaluation levels."""

    def __init__(self, strings, vectors, device="cpu"):
        self.table = {s: torch.as_tensor(v, device=device) for s, v in zip(strings, vectors)}
        self.device = device

    def __call__(self, mission: str) -> torch.Tensor:
        if mission not in self.table:
            self.embed([mission])
        return self.table[mission]

    def embed(self, missions) -> None:
        """Embed the `missions` not in the table yet, in one batch."""
        new = sorted({m for m in missions if m not in self.table})
        if new:
            for m, v in zip(new, shared_encoder().encode(new)):
                self.table[m] = torch.as_tensor(v, device=self.device)

    def warm(self) -> None:
        """Load the sentence encoder now (seconds), not at the first goal it must embed."""
        shared_encoder().load()


class Checkpoint:
    """A trained checkpoint, ready to act: its nets, method, kept skills and goal table.

    `window` overrides the causal attention span at test time (rotary positions make any
    span valid; see models.transformers)."""

    def __init__(self, path: str | Path, device: str = "cpu", window: int | None = None):
        self.path = checkpoint_file(path)  # a folder means its checkpoint.pt; skill_node watches this file
        # on the CPU: only the nets go to `device`, not the optimiser state; `digest` names the file it played
        state, self.digest = load_checkpoint(self.path, digest=True)
        overrides = {"window": int(window)} if window else {}
        self.models, self.method, self.config = models_from_checkpoint(state, device, self.path, **overrides)
        self.models.eval()
        try:
            vocab = state["vocab"]
            self.goals = Goals(vocab["strings"], vocab["vectors"], device)
        except (KeyError, TypeError) as exc:
            raise CheckpointError(f"{self.path}: incompatible checkpoint (no vocabulary: {exc})") from None
        # Skills kept after pruning (Sec. 4.3); a checkpoint saved before training ended has none yet: all K.
        self.kept = sorted(int(k) for k in state.get("kept_skills", {})) if self.method.skills else []
        self.epoch = int(state.get("epoch", 0))
        # each kept skill's name (tvi.library.label_checkpoint, at training): none in older files
        self.labels = {int(k): str(v) for k, v in state.get("skill_labels", {}).items()}
        self.name = state.get("config", {}).get("method", self.method.name)
        self.device = device

    def high_level(self, batch: int = 1, greedy: bool = True, skills: str = "p", min_steps: int = 0) -> HighLevel | None:
        return HighLevel(self.models["p"], self.kept, batch, greedy, skills, min_steps) if self.method.skills else None

    def low_level(self, batch: int = 1, greedy: bool = True) -> LowLevel:
        return LowLevel(self.models["pi"], batch, greedy)

    def agent(self, batch: int = 1, greedy: bool = True, p=None, skills: str = "p", min_steps: int = 0) -> "Agent":
        return Agent(self, batch, greedy, p, skills=skills, min_steps=min_steps)


class Agent:
    """Both levels for B episodes in one process. Tracks a_t-1 itself. `p` replaces the checkpoint's
    high-level net (the RL's policy being trained, which has p's shape), and `primitive` makes the skills
    the actions themselves (flat RL: rl/sac.py ActionChoice), skill k taking action k."""

    def __init__(self, ckpt: Checkpoint, batch: int = 1, greedy: bool = True, p=None, primitive: bool = False,
                 skills: str = "p", min_steps: int = 0):
        self.ckpt, self.batch = ckpt, batch
        kept = None if primitive else ckpt.kept
        self.high = (HighLevel(p, kept, batch, greedy, skills, min_steps) if p is not None
                     else ckpt.high_level(batch, greedy, skills, min_steps))
        self.low = Primitive(batch) if primitive else ckpt.low_level(batch, greedy)
        self.last_action = torch.full((batch,), -1, dtype=torch.long, device=ckpt.device)

    def reset(self, i: int, mission: str, seed: int = 0) -> None:
        goal = self.ckpt.goals(mission)
        if self.high is not None:
            self.high.reset(i, goal, seed)
        self.low.reset(i, goal, seed)
        self.last_action[i] = -1

    def step(self, image, direction) -> tuple[torch.Tensor, Choice | None]:
        """-> actions (B,), p's choice (None for a method without skills)."""
        choice = self.high.step(image, direction, self.last_action) if self.high is not None else None
        actions, _ = self.low.step(image, direction, *((None, None) if choice is None else (choice.k, choice.beta)))
        self.last_action = actions
        return actions, choice


def load_high_level(path, net) -> str:
    """p's weights from the checkpoint at `path` into `net` (a running HighLevel's p), and the file's digest
    (models.checkpoint.file_digest); CheckpointError if the file is not a checkpoint, or its p does not fit."""
    state, digest = load_checkpoint(path, next(net.parameters()).device, digest=True)
    weights = {k[2:]: v for k, v in state["models"].items() if k.startswith("p.")}
    try:
        net.load_state_dict(weights)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: its p does not fit ({str(exc)[:200]})") from None
    return digest


@torch.no_grad()
def replay_high_level(p, batch: dict, kept=None) -> tuple[torch.Tensor, torch.Tensor]:
    """p run on its own choices along recorded episodes (their observations and actions): beta, k (B, T).

    What training's validation scores pi under (no beta_bar, no g, no future). Padded steps are garbage.
    """
    B, T = batch["actions"].shape
    high = HighLevel(p, kept, B)
    for i in range(B):
        high.reset(i, batch["G"][i])
    beta = torch.zeros(B, T, dtype=torch.long, device=high.device)
    k = torch.zeros_like(beta)
    none = torch.full((B,), -1, dtype=torch.long, device=high.device)
    for t in range(T):
        c = high.step(batch["images"][:, t], batch["directions"][:, t], batch["actions"][:, t - 1] if t else none)
        beta[:, t], k[:, t] = c.beta.long(), c.k
    return beta, k
