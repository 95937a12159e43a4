"""Step 4 (paper Sec. 4.5, App. C): online hierarchical RL over the learned skills, ROS-free.

The low-level policy pi stays frozen. The high-level policy pi_psi(beta_t, k_t | h_t, G) starts as a copy
of the offline prior p and is trained by soft actor-critic over its two categorical choices, kept near p:

    maximise  E[ sum_t gamma^t ( r_t - T ( alpha_2 KL(pi_psi(beta | h_t) || p(beta | h_t))
                                         + beta_t alpha_1 KL(pi_psi(k | h_t) || p(k | h_t)) ) ) ]

(T the SAC temperature; alpha_1 = 0.01, alpha_2 = 1, gamma = 0.99, T = 1 by default, Table 4; with a
`target_kl`, T learns as SAC's automatic entropy tuning does, the KL from the prior in its entropy's place). The choices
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

What learns (`tune`, HighLevelSAC): "heads", the default, keeps p's causal transformer trunk frozen and
trains pi_psi's two heads on it, with the critics as Q heads on the same trunk state h_t; the state of every
replayed step is computed once, when its episode is stored (Transitions), and an update is SAC's usual
one over single transitions sampled uniformly. "all" trains every weight, with whole-transformer critics
that start from p's trunk: the replay holds whole episodes and a batch is a padded set of them, as in
training, at about 80 times the cost of an update (docs/BENCHMARKS.md); or, with an `update_span`, one span
of each with the history before it that the networks' attention window lets reach it (rl/replay.py
collate_spans): the same values at those steps, at a cost bounded by the window instead of the episode.
"""

from __future__ import annotations

import copy
import dataclasses

import torch
import torch.nn.functional as F

from ..models.transformers import previous_skill
from ..tvi.objective import categorical_kl
from ..tvi.optim import FlatAdamW
from .replay import PRIOR_FIELDS, Replay, Transitions, collate_episodes, collate_spans


class ActionChoice(torch.nn.Module):
    """A flat policy over primitive actions (a Policy without skills: BC's pi) seen as a high level whose
    skills are the actions and which ends the one in force at every step (beta = 1): with it, and
    agent.Primitive below it, the SAC here is flat SAC over actions, with a KL to whatever prior it is
    given (the pretrained BC policy; a uniform one for SAC from scratch)."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.cfg = dataclasses.replace(policy.cfg, K=policy.cfg.n_actions)
        self.trunk, self.k_head = policy.trunk, policy.action_head  # what the cache and the critics use

    @staticmethod
    def _ends(logits):
        beta = torch.tensor([-30.0, 30.0], device=logits.device, dtype=logits.dtype)  # beta = 1, every step
        return beta.expand(*logits.shape[:-1], 2)

    def forward(self, batch, k_prev=None):
        return self.heads(self.features(batch, k_prev))

    def features(self, batch, k_prev=None):
        return self.policy.features(batch)

    def heads(self, h):
        logits = self.k_head(h)
        return self._ends(logits), logits

    def step(self, cache, image, direction, a_prev, k_prev, G):
        logits = self.policy.step(cache, image, direction, G)
        return self._ends(logits), logits


class UniformChoice(ActionChoice):
    """The prior of flat SAC from scratch: every action equally likely at every step. Its logits are 0 without
    running the policy's trunk, one of the six transformer passes of an update."""

    def features(self, batch, k_prev=None):
        images = batch["images"]
        return torch.zeros(*images.shape[:2], self.policy.cfg.d_model, device=images.device)

    def heads(self, h):
        logits = h.new_zeros(*h.shape[:-1], self.cfg.K)
        return self._ends(logits), logits


TUNE = ("heads", "all")


class HighLevelSAC:
    """The learner: pi_psi (actor, a copy of p), the frozen prior (p, unless another is given), twin
    critics and their targets.

    `tune` says what learns. "all": every weight of pi_psi, and critics that are whole copies of p (its
    trunk, a Q head that starts at 0), updated on padded whole episodes, as the causal networks see them
    when acting. "heads": pi_psi's heads only, on p's trunk, which stays frozen: its state h_t at every
    step of a replayed episode never changes, so it is computed once when the episode is stored, the
    critics are Q heads on it, and an update replays single transitions, sampled uniformly, with no
    transformer in it (the prior's heads read the same h_t). That is what makes SAC's usual update ratio
    affordable on a CPU; what it gives up is fine-tuning the trunk.
    """

    def __init__(self, p, kept, cfg, prior=None, tune: str = "all"):
        """`cfg`: an RLConfig (rl/loop.py), for the objective's coefficients (alpha_1, alpha_2, gamma,
        temperature, target_kl, n_step), polyak, the learning rates and the seed."""
        if tune not in TUNE:
            raise ValueError(f"tune {tune!r}: expected one of {', '.join(TUNE)}")
        if tune == "heads" and prior is not None:
            raise ValueError("tune 'heads' keeps pi_psi on the prior's own trunk: it needs prior=None")
        self.coef, self.tune = cfg, tune
        self.prior = copy.deepcopy(prior if prior is not None else p).eval().requires_grad_(False)
        self.actor = copy.deepcopy(p).train()
        K = p.cfg.K
        # the objective lives on the kept skills only (pi_psi never chooses another): their columns of the
        # networks' K outputs, and each skill id's place among them
        device = next(p.parameters()).device
        self.kept = torch.tensor(sorted(kept) if kept else range(K), device=device)
        self.place = torch.zeros(K, dtype=torch.long, device=device)
        self.place[self.kept] = torch.arange(len(self.kept), device=device)
        if tune == "heads":
            self.actor.requires_grad_(False)
            trained = [m for m in (getattr(self.actor, "beta_head", None), self.actor.k_head) if m is not None]
            for m in trained:
                m.requires_grad_(True)
            self.critics = [copy.deepcopy(p.k_head).train().requires_grad_(True) for _ in range(2)]
            last = lambda q: q[-1]  # noqa: E731
        else:
            trained = [self.actor]
            self.critics = [copy.deepcopy(p).train() for _ in range(2)]
            last = lambda q: q.k_head[-1]  # noqa: E731
        for q in self.critics:  # p's features; a Q head that starts at 0
            torch.nn.init.zeros_(last(q).weight)
            torch.nn.init.zeros_(last(q).bias)
        self.targets = [copy.deepcopy(q).eval().requires_grad_(False) for q in self.critics]
        # Adam (AdamW without weight decay) on the weights as one flat tensor: a few ops a step for all of them,
        # which matters for small heads, and torch.optim's first step would import torch._dynamo (1.3 s a process)
        self.opt_actor = FlatAdamW([w for m in trained for w in m.parameters()], lr=cfg.lr, weight_decay=0.0)
        self.opt_critic = FlatAdamW([w for q in self.critics for w in q.parameters()], lr=cfg.critic_lr,
                                    weight_decay=0.0)
        # SAC's automatic entropy tuning with the KL from the prior in place of the entropy: T rises while
        # pi_psi's per-step KL cost is above target_kl and falls while below
        learned = bool(cfg.target_kl)  # 0: T stays fixed
        self.log_temperature = torch.tensor(float(cfg.temperature), device=device).log().requires_grad_(learned)
        self.opt_temperature = FlatAdamW([self.log_temperature], lr=cfg.temperature_lr, weight_decay=0.0) if learned else None
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.updates = 0
        # what reaches step t of a causal network: each layer attends to the window - 1 steps before, and one
        # step more, since the first step of a crop reads "no previous action or skill yet"
        net = self.actor.cfg
        self.context = net.n_layers * (net.window - 1) + 1

    # -- replay --------------------------------------------------------------------------------------------
    def new_replay(self, capacity: int):
        return Transitions(capacity) if self.tune == "heads" else Replay(capacity)

    def restore_replay(self, state: dict, where) -> "Transitions | Replay":
        """A saved run's replay, as the kind this learner keeps; ValueError naming `where` when it lacks a field
        this learner replays (stored by an older last-rl)."""
        replay = type(self.new_replay(1)).from_state(state)
        missing = PRIOR_FIELDS - set(replay.data or PRIOR_FIELDS) if self.tune == "heads" else set()
        if missing:
            raise ValueError(f"{where}: its replay was stored by an older last-rl (no {', '.join(sorted(missing))}); "
                             "use another --out")
        return replay

    def remember(self, replay, records: list[dict]) -> None:
        """Store collected episodes: whole ("all"), or as transitions with the frozen trunk's state ("heads")."""
        if self.tune == "all":
            for r in records:
                replay.add(r)
            return
        batch = collate_episodes(records, self.actor.cfg.K, next(self.actor.parameters()).device)
        inputs, k_prev = self._inputs(batch)
        self.actor.eval()
        with torch.no_grad():
            h = self.actor.features(inputs, k_prev)
        steps = self._transitions(batch)
        now, after = steps.pop("now"), steps.pop("after")
        steps["h"], steps["h_next"] = now(h), after(h)
        with torch.no_grad():  # the frozen prior's choices there never change either: stored, not recomputed
            steps["prior_beta"], steps["prior_k"] = self._heads(self.prior, steps["h"])
            steps["prior_beta_next"], steps["prior_k_next"] = self._heads(self.prior, steps["h_next"])
        replay.add({n: v.cpu() for n, v in steps.items()})

    def sample(self, replay, n: int, device) -> dict:
        """A batch of `n` transitions ("heads"), or of `n` padded whole episodes or spans of episodes ("all")."""
        if self.tune == "heads":
            return replay.sample(n, self.generator, device)
        K, span = self.actor.cfg.K, self.coef.update_span
        if span:
            return collate_spans(replay.sample(n, self.generator, by_length=True), span, self.context,
                                 self.coef.n_step, self.generator, K, device)
        return collate_episodes(replay.sample(n, self.generator), K, device)

    # -- the quantities of the objective ------------------------------------------------------------------
    def _inputs(self, batch):
        K = self.actor.cfg.K
        return ({"images": batch["images"], "directions": batch["directions"], "actions": batch["actions"],
                 "G": batch["G"], "mask": batch["net_mask"]}, previous_skill(F.one_hot(batch["k"], K).float()))

    def _dist(self, logits, kept_only: bool = False):
        """log pi(beta) and log pi(k) over the kept skills, from a network's (beta, k) logits (k's over all K
        skills, or `kept_only`)."""
        beta, k = logits
        return beta.log_softmax(-1), (k if kept_only else k[..., self.kept]).log_softmax(-1)

    def _kept(self, head: torch.nn.Sequential, h):
        """A k head (Linear, ReLU, Linear) on trunk states h, its last layer computed for the kept skills
        only: with 2-12 kept of K = 100 that layer was 44% of a heads-only update's products."""
        last = head[-1]
        return F.linear(head[:-1](h), last.weight[self.kept], last.bias[self.kept])

    def _heads(self, net, h):
        """log pi(beta), log pi(k) of a network's heads on trunk states h (--tune heads)."""
        k = self._kept(net.k_head, h)
        beta = net.beta_head(h) if hasattr(net, "beta_head") else ActionChoice._ends(k)
        return self._dist((beta, k), kept_only=True)

    def _transitions(self, batch) -> dict:
        """An episode batch's real steps t as single transitions: k_t executed, k_t-1 in force before it,
        first (t = 0: a skill must be chosen), the n-step return R_t = sum_i<n' gamma^i r_t+i with
        n' = min(n_step, steps left), its discount gamma^n', the skill k_t+n'-1 in force on arrival at
        t+n', and done (the episode terminated within the n' steps: nothing to bootstrap; a time limit
        bootstraps from the final observation). "now" and "after" pick a (B, T+1, ...) tensor's values at
        each transition's step t and at t+n'."""
        mask, k, gamma, n = batch["mask"], batch["k"], self.coef.gamma, self.coef.n_step
        B, T = mask.shape
        steps = torch.arange(T, device=mask.device).expand(B, T)
        ahead = (batch["last"].unsqueeze(1) - steps).clamp(1, n)  # n' (>= 1 at every real step)
        r = F.pad(batch["rewards"], (0, n))  # 0 past each episode's end
        R = sum(gamma ** i * r[:, i:i + T] * (i < ahead) for i in range(n))
        arrive = steps + ahead  # the step bootstrapped from, 1 .. last
        done = (arrive == batch["last"].unsqueeze(1)) & batch["terminated"].unsqueeze(1)
        flat = (torch.arange(B, device=mask.device).unsqueeze(1) * (T + 1) + arrive)[mask]
        return {"k": k[:, :-1][mask], "k_prev": k.roll(1, 1)[:, :-1][mask], "first": (steps == 0)[mask],
                "reward": R[mask], "discount": (gamma ** ahead.float())[mask],
                "k_next": k.gather(1, arrive - 1)[mask], "done": done[mask],
                "now": lambda x: x[:, :-1][mask], "after": lambda x: x.flatten(0, 1)[flat]}

    def kl_cost(self, log_beta, log_k, prior_beta, prior_k, first):
        """What the objective charges a step before the temperature (its KL terms): alpha_1 KL_k where a skill must
        be chosen (`first`), else alpha_2 KL_beta + pi_psi(beta = 1) alpha_1 KL_k."""
        c = self.coef
        kl_k = (log_k.exp() * (log_k - prior_k)).sum(-1)
        kl_beta = categorical_kl(log_beta, prior_beta)
        return torch.where(first, c.alpha_1 * kl_k, c.alpha_2 * kl_beta + log_beta[..., 1].exp() * c.alpha_1 * kl_k)

    def value(self, log_beta, log_k, prior_beta, prior_k, q, k_in_force, first):
        """U(h, k_in_force) (any leading shape; distributions and q over the kept skills, k_in_force a place
        among them): the objective's value of arriving at h with that skill in force (`first`: the episode's
        first step, where a skill must be chosen)."""
        p_end = torch.where(first, 1.0, log_beta[..., 1].exp())
        stay = q.gather(-1, k_in_force.unsqueeze(-1)).squeeze(-1)
        return ((1 - p_end) * stay + p_end * (log_k.exp() * q).sum(-1)
                - self.temperature * self.kl_cost(log_beta, log_k, prior_beta, prior_k, first))

    @property
    def temperature(self) -> torch.Tensor:
        """T: fixed, or learned towards `target_kl` (no gradient flows into it from the other losses)."""
        return self.log_temperature.detach().exp()

    def _terms(self, batch, critics_grad: bool = True) -> dict:
        """Per transition: the actor's distributions at h_t (with their gradient) and the prior's, the critics'
        Q(h_t, .), and at h_t+1 ("next") the actor's and prior's distributions and the target critics'
        min Q, beside the transition's fields (`_transitions`)."""
        if self.tune == "heads":  # a transitions batch: the heads read the stored trunk states
            h, h1 = batch["h"], batch["h_next"]
            lb, lk = self._heads(self.actor, h)
            pb, pk = batch["prior_beta"], batch["prior_k"]
            with torch.no_grad():
                nxt = [*self._heads(self.actor, h1), batch["prior_beta_next"], batch["prior_k_next"],
                       torch.min(*[self._kept(t, h1) for t in self.targets])]
            with torch.set_grad_enabled(critics_grad):
                qs = [self._kept(q, h) for q in self.critics]
            return {"log_beta": lb, "log_k": lk, "prior_beta": pb, "prior_k": pk, "q": qs, "next": nxt, **batch,
                    **{f: self.place[batch[f]] for f in ("k", "k_prev", "k_next")}}
        # an episode batch: every network runs once over the padded episodes; step t's h_t is position t,
        # the state it bootstraps from position t+n'
        inputs, k_prev = self._inputs(batch)
        tr = self._transitions(batch)
        now, after = tr.pop("now"), tr.pop("after")
        lb, lk = self._dist(self.actor(inputs, k_prev))
        with torch.no_grad():
            pb, pk = self._dist(self.prior(inputs, k_prev))
            qt = torch.min(*[t(inputs, k_prev)[1][..., self.kept] for t in self.targets])
        with torch.set_grad_enabled(critics_grad):
            qs = [now(q(inputs, k_prev)[1][..., self.kept]) for q in self.critics]
        return {"log_beta": now(lb), "log_k": now(lk), "prior_beta": now(pb), "prior_k": now(pk), "q": qs,
                "next": [after(x.detach()) for x in (lb, lk, pb, pk, qt)],
                **tr, **{f: self.place[tr[f]] for f in ("k", "k_prev", "k_next")}}

    def _y(self, t) -> torch.Tensor:
        """y_t = R_t + gamma^n' (1 - done_t) U_target(h_t+n', k_t+n'-1) (n' = 1: r_t + gamma U(h_t+1, k_t)): the
        skill of the last summed step is in force on arrival, which is never an episode's first step."""
        u = self.value(*t["next"], t["k_next"], torch.zeros_like(t["first"]))
        return t["reward"] + t["discount"] * (~t["done"]).float() * u

    def targets_of(self, batch) -> torch.Tensor:
        """The critics' regression targets for an episode batch ("all"), (B, T) with 0 past each end."""
        with torch.no_grad():
            y = self._y(self._terms(batch, critics_grad=False))
        out = torch.zeros(batch["mask"].shape, dtype=y.dtype, device=y.device)
        out[batch["mask"]] = y
        return out

    def update(self, batch, actor: bool = True) -> dict:
        """One gradient step of the critics, then of the actor (and the temperature) unless not `actor`, then
        the targets follow. Each network runs once: the actor's distributions (detached) and the critics'
        values from before their step serve the other's loss."""
        return self._update(batch, actor)

    def _update(self, batch, actor: bool = True) -> dict:
        for net in (self.actor, *self.critics):  # acting through the test-time hierarchy set eval mode
            net.train()
        t = self._terms(batch)
        with torch.no_grad():
            y = self._y(t)
        k_t = t["k"].unsqueeze(-1)
        q_loss = sum(((q.gather(-1, k_t).squeeze(-1) - y) ** 2).mean() for q in t["q"])
        self.opt_critic.zero_grad()
        q_loss.backward()
        self.opt_critic.step()

        # the actor chooses at step t with k_t-1 in force (the skill it may keep)
        q = torch.min(*t["q"]).detach()
        j = self.value(t["log_beta"], t["log_k"], t["prior_beta"], t["prior_k"], q, t["k_prev"], t["first"])
        pi_loss = -j.mean()
        if actor:
            self.opt_actor.zero_grad()
            pi_loss.backward()
            self.opt_actor.step()

        with torch.no_grad():
            for q_net, tq in zip(self.critics, self.targets):
                for w, wt in zip(q_net.parameters(), tq.parameters()):
                    wt.lerp_(w, self.coef.polyak)
            kl_beta = categorical_kl(t["log_beta"], t["prior_beta"]).mean()
            cost = self.kl_cost(t["log_beta"], t["log_k"], t["prior_beta"], t["prior_k"], t["first"]).mean()
        if self.opt_temperature is not None and actor:
            t_loss = -self.log_temperature * (cost - self.coef.target_kl)
            self.opt_temperature.zero_grad()
            t_loss.backward()
            self.opt_temperature.step()
        self.updates += 1
        return {"q_loss": q_loss.item(), "pi_loss": pi_loss.item(), "kl_beta": kl_beta.item(), "kl_cost": cost.item(),
                "temperature": self.temperature.item(), "q_mean": y.mean().item()}

    # -- checkpoints --------------------------------------------------------------------------------------
    def nonfinite(self) -> list[str]:
        """The learned networks (and the temperature) holding a weight that is nan or infinite."""
        nets = {"the actor pi_psi": self.actor, **{f"critic {i + 1}": q for i, q in enumerate(self.critics)}}
        bad = [name for name, net in nets.items() if not all(bool(torch.isfinite(w).all()) for w in net.parameters())]
        return bad + ([] if bool(torch.isfinite(self.log_temperature)) else ["the temperature"])

    def state(self) -> dict:
        return {"actor": self.actor.state_dict(), "critics": [q.state_dict() for q in self.critics],
                "targets": [t.state_dict() for t in self.targets], "opt_actor": self.opt_actor.state_dict(),
                "opt_critic": self.opt_critic.state_dict(), "generator": self.generator.get_state(),
                "updates": self.updates, "log_temperature": self.log_temperature.detach().cpu(),
                **({"opt_temperature": self.opt_temperature.state_dict()} if self.opt_temperature else {})}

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
        with torch.no_grad():
            self.log_temperature.copy_(state["log_temperature"])
        if self.opt_temperature is not None:
            self.opt_temperature.load_state_dict(state["opt_temperature"])


__all__ = ["ActionChoice", "TUNE", "HighLevelSAC", "UniformChoice"]
