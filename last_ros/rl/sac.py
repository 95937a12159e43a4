"""Step 4 (paper Sec. 4.5, App. C): online hierarchical RL over the learned skills, ROS-free.

The low-level policy pi stays frozen. The high-level policy pi_psi(beta_t, k_t | h_t, G) starts as a copy
of the offline prior p and is trained by soft actor-critic over its two categorical choices, kept near p:

    maximise  E[ sum_t gamma^t ( r_t - T ( alpha_2 KL(pi_psi(beta | h_t) || p(beta | h_t))
                                         + beta_t alpha_1 KL(pi_psi(k | h_t) || p(k | h_t)) ) ) ]

(T the SAC temperature; alpha_1 = 0.01, alpha_2 = 1, gamma = 0.99, T = 1 by default, Table 4). The choices
are made as the test-time hierarchy makes them (last_ros.agent: beta_1 = 1, the skill held until
pi_psi ends it, kept skills only): at every step pi_psi decides whether the skill in force ends, and if it
does which one follows. That is the intra-option view of skills (Sutton, Precup and Singh 1999): twin
critics Q_1, Q_2(h_t, k) value running skill k from step t, and the value of arriving at h with k in force is

    U(h, k) = pi_psi(beta=0 | h) Q(h, k) + pi_psi(beta=1 | h) [ sum_k' pi_psi(k' | h) Q(h, k') - T alpha_1 KL_k(h) ]
              - T alpha_2 KL_beta(h)

(at an episode's first step beta = 1 and the first term goes). The critics regress
r_t + gamma (1 - terminated) U_target(h_t+1, k_t), with Q_target the smaller of two slowly
following copies; the actor maximises U(h_t, k_t-1) under the critics, every step of replayed episodes.
Both expectations over the discrete choices are taken exactly, as discrete SAC does, rather than
estimated with Gumbel-softmax samples: the same gradient, without its variance.

The networks are causal transformers over whole episodes (the critics have p's shape and start from its
trunk), so the replay holds whole episodes and a batch is a padded set of them, as in training.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..tvi.objective import categorical_kl
from ..tvi.train import previous_skill


@dataclass
class Coefficients:
    alpha_1: float = 0.01  # weight of KL(pi_psi(k) || p(k)), at the steps where a skill is chosen
    alpha_2: float = 1.0  # weight of KL(pi_psi(beta) || p(beta)), every step
    gamma: float = 0.99
    temperature: float = 1.0  # SAC's: scales both KL terms
    polyak: float = 0.005  # how fast the target critics follow


class Replay:
    """Whole episodes, up to `capacity` steps (the oldest go first): what the causal networks replay."""

    def __init__(self, capacity: int):
        self.capacity, self.episodes, self.steps = capacity, [], 0

    def add(self, episode: dict) -> None:
        self.episodes.append(episode)
        self.steps += len(episode["actions"])
        while self.steps > self.capacity and len(self.episodes) > 1:
            self.steps -= len(self.episodes.pop(0)["actions"])

    def sample(self, n: int, generator: torch.Generator) -> list[dict]:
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
            "rewards": torch.as_tensor(t["rewards"]), "terminated": bool(t["terminated"]), "goal": goal.cpu()}


def collate_episodes(eps: list[dict], K: int, device) -> dict:
    """A padded batch over T+1 steps (the last observation of each episode included, to bootstrap from):
    images, directions, actions (a_t; 0 past the end), k (B, T+1) executed skills, rewards (B, T), mask
    (B, T) real steps, last (B,) index of each final observation, terminated (B,), G."""
    B, T = len(eps), max(len(e["actions"]) for e in eps)
    images = torch.zeros(B, T + 1, 7, 7, 3, dtype=torch.long)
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


class ActionChoice(torch.nn.Module):
    """A flat policy over primitive actions (a Policy without skills: BC's pi) seen as a high level whose
    skills are the actions and which ends the one in force at every step (beta = 1): with it, and
    agent.Primitive below it, the SAC here is flat SAC over actions, with a KL to whatever prior it is
    given (the pretrained BC policy; a uniform one for SAC from scratch)."""

    def __init__(self, policy):
        super().__init__()
        import dataclasses

        self.policy = policy
        self.cfg = dataclasses.replace(policy.cfg, K=policy.cfg.n_actions)
        self.trunk, self.k_head = policy.trunk, policy.action_head  # what the cache and the critics use

    @staticmethod
    def _ends(logits):
        beta = torch.tensor([-30.0, 30.0], device=logits.device, dtype=logits.dtype)  # beta = 1, every step
        return beta.expand(*logits.shape[:-1], 2)

    def forward(self, batch, k_prev=None):
        logits = self.policy(batch, None)
        return self._ends(logits), logits

    def step(self, cache, image, direction, a_prev, k_prev, G):
        logits = self.policy.step(cache, image, direction, G)
        return self._ends(logits), logits


class HighLevelSAC:
    """The learner: pi_psi (actor, a copy of p), the frozen prior (p, unless another is given), twin
    critics and their targets."""

    def __init__(self, p, kept, coef: Coefficients | None = None, lr: float = 3e-4, seed: int = 0, prior=None):
        self.coef = coef or Coefficients()
        self.prior = copy.deepcopy(prior if prior is not None else p).eval().requires_grad_(False)
        self.actor = copy.deepcopy(p).train()
        K = p.cfg.K
        self.allowed = torch.zeros(K, dtype=torch.bool)
        self.allowed[list(kept) if kept else slice(None)] = True
        self.allowed = self.allowed.to(next(p.parameters()).device)
        self.critics = [copy.deepcopy(p).train() for _ in range(2)]
        for q in self.critics:  # p's features; a Q head that starts at 0
            torch.nn.init.zeros_(q.k_head[-1].weight)
            torch.nn.init.zeros_(q.k_head[-1].bias)
        self.targets = [copy.deepcopy(q).eval().requires_grad_(False) for q in self.critics]
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.opt_critic = torch.optim.Adam([w for q in self.critics for w in q.parameters()], lr=lr)
        self.generator = torch.Generator().manual_seed(seed)
        self.updates = 0

    # -- the quantities of the objective, at every step of a batch --------------------------------------
    def _inputs(self, batch):
        K = self.actor.cfg.K
        return ({"images": batch["images"], "directions": batch["directions"], "actions": batch["actions"],
                 "G": batch["G"], "mask": batch["net_mask"]}, previous_skill(F.one_hot(batch["k"], K).float()))

    def _policy(self, net, batch):
        """log pi(beta) (B, T+1, 2) and log pi(k) (B, T+1, K) over the kept skills."""
        inputs, k_prev = self._inputs(batch)
        beta, k = net(inputs, k_prev)
        # a large finite logit, not -inf: no NaN reaches a gradient through the skills left out
        return beta.log_softmax(-1), k.masked_fill(~self.allowed, -1e9).log_softmax(-1)

    def _q(self, net, batch):
        inputs, k_prev = self._inputs(batch)
        return net(inputs, k_prev)[1]  # (B, T+1, K): the k head, read as Q(h_t, k)

    def value(self, log_beta, log_k, prior_beta, prior_k, q, k_in_force, first):
        """U(h_t, k_in_force) at every step (B, T+1): the objective's value of arriving at h_t with that
        skill in force (`first`: the episode's first step, where a skill must be chosen)."""
        c = self.coef
        pk = log_k.exp()
        kl_k = (pk * (log_k - prior_k)).sum(-1)  # off the kept skills pk is 0
        kl_beta = categorical_kl(log_beta, prior_beta)
        switch = (pk * q.masked_fill(~self.allowed, 0.0)).sum(-1) - c.temperature * c.alpha_1 * kl_k
        stay = q.gather(-1, k_in_force.unsqueeze(-1)).squeeze(-1)
        p_end = log_beta[..., 1].exp()
        return torch.where(first, switch, (1 - p_end) * stay + p_end * switch - c.temperature * c.alpha_2 * kl_beta)

    def _first(self, batch) -> torch.Tensor:
        B, T1 = batch["k"].shape
        first = torch.zeros(B, T1, dtype=torch.bool, device=batch["k"].device)
        first[:, 0] = True
        return first

    def _targets(self, batch, log_beta, log_k, prior_beta, prior_k, q_target) -> torch.Tensor:
        """y_t = r_t + gamma (1 - terminated) U_target(h_t+1, k_t) for every real step (B, T)."""
        u = self.value(log_beta, log_k, prior_beta, prior_k, q_target, batch["k"].roll(1, 1), self._first(batch))
        nxt = u[:, 1:]  # U(h_t+1, k_t): the skill of step t is in force on arrival at t+1
        steps = torch.arange(nxt.shape[1], device=nxt.device)
        end = steps.unsqueeze(0) == (batch["last"] - 1).unsqueeze(1)  # the step whose action ended the episode
        cut = end & batch["terminated"].unsqueeze(1)  # terminated: nothing after it; a time limit bootstraps
        return batch["rewards"] + self.coef.gamma * (~cut).float() * nxt

    def targets_of(self, batch) -> torch.Tensor:
        """The critics' regression targets for a batch, from the actor, the prior and the target critics."""
        with torch.no_grad():
            q = torch.min(*[self._q(t, batch) for t in self.targets])
            return self._targets(batch, *self._policy(self.actor, batch), *self._policy(self.prior, batch), q)

    def update(self, batch) -> dict:
        """One gradient step of the critics, then of the actor, then the targets follow. Each network runs
        once: the actor's distributions (detached) and the critics' values from before their step serve
        the other's loss."""
        mask = batch["mask"].float()
        n = mask.sum().clamp_min(1)
        for net in (self.actor, *self.critics):  # acting through the test-time hierarchy set eval mode
            net.train()
        log_beta, log_k = self._policy(self.actor, batch)
        with torch.no_grad():
            prior_beta, prior_k = self._policy(self.prior, batch)
            q_target = torch.min(*[self._q(t, batch) for t in self.targets])
            y = self._targets(batch, log_beta.detach(), log_k.detach(), prior_beta, prior_k, q_target)
        qs = [self._q(q, batch) for q in self.critics]
        k_t = batch["k"][:, :-1].unsqueeze(-1)
        q_loss = sum((((q[:, :-1].gather(-1, k_t).squeeze(-1) - y) ** 2) * mask).sum() / n for q in qs)
        self.opt_critic.zero_grad(set_to_none=True)
        q_loss.backward()
        self.opt_critic.step()

        # the actor chooses at step t with k_t-1 in force (the skill it may keep)
        q = torch.min(*qs).detach()
        j = self.value(log_beta, log_k, prior_beta, prior_k, q, batch["k"].roll(1, 1), self._first(batch))[:, :-1]
        pi_loss = -(j * mask).sum() / n
        self.opt_actor.zero_grad(set_to_none=True)
        pi_loss.backward()
        self.opt_actor.step()

        with torch.no_grad():
            for q_net, t in zip(self.critics, self.targets):
                for w, wt in zip(q_net.parameters(), t.parameters()):
                    wt.lerp_(w, self.coef.polyak)
            kl_beta = (categorical_kl(log_beta, prior_beta)[:, :-1] * mask).sum() / n
        self.updates += 1
        return {"q_loss": q_loss.item(), "pi_loss": pi_loss.item(), "kl_beta": kl_beta.item(),
                "q_mean": (y * mask).sum().item() / n.item()}

    # -- checkpoints --------------------------------------------------------------------------------------
    def state(self) -> dict:
        return {"actor": self.actor.state_dict(), "critics": [q.state_dict() for q in self.critics],
                "targets": [t.state_dict() for t in self.targets], "opt_actor": self.opt_actor.state_dict(),
                "opt_critic": self.opt_critic.state_dict(), "generator": self.generator.get_state(),
                "updates": self.updates}

    def load(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        for q, s in zip(self.critics, state["critics"]):
            q.load_state_dict(s)
        for t, s in zip(self.targets, state["targets"]):
            t.load_state_dict(s)
        self.opt_actor.load_state_dict(state["opt_actor"])
        self.opt_critic.load_state_dict(state["opt_critic"])
        self.generator.set_state(state["generator"])
        self.updates = state["updates"]


def kl_to_prior(sac: HighLevelSAC, batch) -> float:
    """Mean KL(pi_psi || p) of both choices over a batch's real steps (how far the actor moved)."""
    with torch.no_grad():
        lb, lk = sac._policy(sac.actor, batch)
        pb, pk = sac._policy(sac.prior, batch)
        m = batch["mask"].float()
        kb = categorical_kl(lb, pb)[:, :-1]
        kk = (lk.exp() * (lk - pk)).sum(-1)[:, :-1]
        return float(((kb + kk) * m).sum() / m.sum().clamp_min(1))


__all__ = ["ActionChoice", "Coefficients", "Replay", "HighLevelSAC", "collate_episodes", "episode_record",
           "kl_to_prior"]
