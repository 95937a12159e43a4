"""The objective of step 2 (paper Sec. 4.2-4.3, App. D-E), term by term.

Shapes: B trajectories, T steps (padded; `mask` is True on real steps), K
skills. `beta` is the skill-switch variable (1: a new skill starts at t), `k`
the skill id, `beta_bar` the LLM's boundaries. Everything is natural log.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def gumbel_st(logits: torch.Tensor, tau: float = 1.0) -> torch.Tensor:
    """A Gumbel-softmax sample, one-hot forward, soft gradient backward (straight-through)."""
    return F.gumbel_softmax(logits, tau=tau, hard=True, dim=-1)


def switch_probability(beta_logits: torch.Tensor, beta_bar: torch.Tensor, mask: torch.Tensor,
                       constrained: bool = True) -> torch.Tensor:
    """q(beta_t = 1) under the constraint of Eq. 4: beta_bar_t * q(beta_t = 1 | .), and beta_1 = 1.

    (B, T); 0 on padding. Without the constraint (an ablation) a boundary may
    fall anywhere.
    """
    p1 = beta_logits.softmax(-1)[..., 1]
    if constrained:
        p1 = p1 * beta_bar.float()
    p1 = torch.cat([torch.ones_like(p1[:, :1]), p1[:, 1:]], 1)  # beta_1 = 1: the first step starts a skill
    return p1 * mask.float()


def sample_skills(beta_logits, k_logits, beta_bar, mask, tau: float = 1.0, constrained: bool = True,
                  hard_k: torch.Tensor | None = None):
    """Sample beta_:T and k_:T with the process of Eq. 4 (straight-through Gumbel-softmax).

        beta_t ~ beta_bar_t * q(beta_t | .),   k_t ~ beta_t * q(k_t | .) + (1 - beta_t) * delta(k_t = k_t-1)

    Returns beta (B, T) in {0, 1} and k (B, T, K) one-hot, both carrying
    straight-through gradients to the logits. `hard_k`, if given, replaces the
    Gumbel draw of k (used to decode with argmax).
    """
    b = gumbel_st(beta_logits, tau)[..., 1]
    if constrained:
        b = b * beta_bar.float()
    b = torch.cat([torch.ones_like(b[:, :1]), b[:, 1:]], 1) * mask.float()
    draw = gumbel_st(k_logits, tau) if hard_k is None else hard_k
    return b, HeldSkills.apply(b, draw)


class HeldSkills(torch.autograd.Function):
    """k_t = b_t draw_t + (1 - b_t) k_t-1 of Eq. 4, for b in {0, 1} with b_1 = 1 (a hard sample), in closed
    form: k_t is the draw at the last switch at or before t. Its gradients are the step-by-step form's
    (`held_stepwise`) within float rounding: with A_t = dL/dk_t + (1 - b_t+1) A_t+1 (the step's own gradient
    and what the later steps of its skill pass back), dL/ddraw_t = b_t A_t and dL/db_t = <draw_t - k_t-1, A_t>.
    A_t, the sum of dL/dk over t and the rest of its segment, is a difference of suffix sums, taken in
    float64 so that a long episode's tail costs no digits."""

    @staticmethod
    def forward(ctx, b, draw):  # b (B, T), draw (B, T, K) -> k (B, T, K)
        switch = b > 0.5
        k = draw.gather(1, last_switch(switch)[..., None].expand_as(draw))
        ctx.save_for_backward(b, draw, k, switch)
        return k

    @staticmethod
    def backward(ctx, grad_k):
        b, draw, k, switch = ctx.saved_tensors
        B, T, K = draw.shape
        at = torch.where(switch, torch.arange(T, device=b.device).expand(B, T), T)  # T: no switch at t
        after = F.pad(at[:, 1:], (0, 1), value=T)  # the first candidate after t
        nxt = after.flip(1).cummin(1).values.flip(1)  # the next switch after t (T: none)
        suffix = F.pad(grad_k.double().flip(1).cumsum(1).flip(1), (0, 0, 0, 1))  # (B, T + 1, K): sum over s >= t
        A = (suffix[:, :T] - suffix.gather(1, nxt[..., None].expand(-1, -1, K))).to(grad_k.dtype)
        grad_b = ((draw - F.pad(k[:, :-1], (0, 0, 1, 0))) * A).sum(-1) if ctx.needs_input_grad[0] else None
        return grad_b, (b.unsqueeze(-1) * A if ctx.needs_input_grad[1] else None)


def held_stepwise(b: torch.Tensor, draw: torch.Tensor) -> torch.Tensor:
    """k_t = b_t draw_t + (1 - b_t) k_t-1 (Eq. 4) a step at a time, as `sample_skills` computed it before
    issue 41: for the tests and bench/train_throughput.py, which hold `HeldSkills` to it and time both. Its
    backward is O(T^2 B K): each step's slice of `draw` gets a gradient the size of all of `draw`."""
    B, T, K = draw.shape
    ks, k = [], torch.zeros(B, K, device=draw.device, dtype=draw.dtype)
    for t in range(T):
        bt = b[:, t:t + 1]
        k = bt * draw[:, t] + (1 - bt) * k
        ks.append(k)
    return torch.stack(ks, 1)


def last_switch(beta: torch.Tensor) -> torch.Tensor:
    """(B, T): the index of the last step at or before t where beta_t (0 before any)."""
    B, T = beta.shape
    steps = torch.arange(T, device=beta.device).expand(B, T)
    return torch.cummax(torch.where(beta.bool(), steps, torch.zeros_like(steps)), dim=1).values


def hold(k_choice: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """k_t = k_choice_t where beta_t, else k_t-1 (beta_1 = 1): each step takes its last boundary's choice."""
    return k_choice.gather(1, last_switch(beta))


def decode(beta_logits, k_logits, beta_bar, mask, constrained: bool = True):
    """The most likely skills under the constraint: beta (B, T) long, k (B, T) long (held between boundaries)."""
    beta = (switch_probability(beta_logits, beta_bar, mask, constrained) > 0.5) & mask
    return beta.long(), hold(k_logits.argmax(-1), beta)


def categorical_kl(q_logits: torch.Tensor, p_logits: torch.Tensor) -> torch.Tensor:
    """KL(q || p) per step over the last dim."""
    q_log = q_logits.log_softmax(-1)
    return (q_log.exp() * (q_log - p_logits.log_softmax(-1))).sum(-1)


def policy_nll(action_logits, actions, mask) -> torch.Tensor:
    """-sum_t log pi(a_t | o_:t, k_t, G): the reconstruction term of Eq. 3, summed over real steps."""
    nll = F.cross_entropy(action_logits.transpose(1, 2), actions, reduction="none")
    return (nll * mask.float()).sum()


def kl_beta(q_beta_logits, p_beta_logits, beta_bar, mask, constrained: bool = True) -> torch.Tensor:
    """sum_t>1 KL[q~(beta_t | o_:T, a_:T, beta_bar_t, g_:T, G) || p(beta_t | o_:t, a_:t-1, beta_:t-1, k_:t-1, G)] (Eq. 3).

    q~ is q under the constraint of Eq. 4, q~(beta_t = 1) = beta_bar_t q(beta_t = 1): where the LLM put
    no boundary it puts all its mass on beta_t = 0, and the term is -log p(beta_t = 0). The paper applies
    the constraint to p as well, which would make these terms 0; but p runs online without beta_bar and
    decides at every step, and trained only at the LLM's boundaries (where q nearly always switches) it
    learned to switch at nearly every step. Scored against q~ everywhere,
    p learns where q ends a skill. t = 1 is left out: beta_1 = 1 for both. Without the constraint (an
    ablation) beta_bar plays no part.
    """
    free = mask.clone()
    free[:, 0] = False
    boundary = beta_bar.bool() if constrained else torch.ones_like(mask)
    kl = torch.where(boundary, categorical_kl(q_beta_logits, p_beta_logits), -p_beta_logits.log_softmax(-1)[..., 0])
    return (kl * free.float()).sum()


def kl_k(q_k_logits, p_k_logits, switch_p, mask) -> torch.Tensor:
    """sum_t KL[q(k_t | o_:T, a_:T, beta_t, k_t-1, g_:T, G) || p(k_t | o_:t, a_:t-1, k_:t-1, beta_:t, G)] (Eq. 3).

    When beta_t = 0 both copy k_t-1 and the KL is 0, so the term is weighted by
    q(beta_t = 1) (`switch_p`, from `switch_probability`).
    """
    return (categorical_kl(q_k_logits, p_k_logits) * switch_p * mask.float()).sum()


def mdl_loss(q_k_probs, switch_p, k_prev, mask) -> torch.Tensor:
    """L_MDL (Sec. 4.3, App. E, Eq. appmdl): the entropy of each step's code distribution.

        m_t(k) = q_t(k) q_t(beta_t = 1) + q_t(beta_t = 0) 1[k = k_t-1],   L_MDL = -sum_t sum_k m_t(k) log m_t(k)

    q_k_probs (B, T, K); switch_p (B, T) = q_t(beta_t = 1); k_prev (B, T, K)
    one-hot k_t-1 (zeros at t = 1, where switch_p = 1).
    """
    s = switch_p.unsqueeze(-1)
    m = q_k_probs * s + (1 - s) * k_prev
    h = -(m * m.clamp_min(1e-12).log()).sum(-1)
    return (h * mask.float()).sum()


def love_compression(q_k_probs, beta, mask) -> torch.Tensor:
    """LOVE's compression term (App. E, Eq. love): L_CL = E[sum_t beta_t H(q_t(k))].

    `beta` is the sampled switch (straight-through) as LOVE uses it; the skill
    chosen at t-1 plays no part.
    """
    h = -(q_k_probs * q_k_probs.clamp_min(1e-12).log()).sum(-1)
    return (beta * h * mask.float()).sum()


def mdl_prior(q_k_probs, switch_p, mask) -> torch.Tensor:
    """The code length of q's segmentation against priors fitted to it (a two-part MDL code, as LOVE
    measures description length; an alternative to App. E's per-step entropy).

    Every step after the first codes beta_t under the prior switch rate rho, every switch codes k_t
    under the prior skill usage pbar:

        L = sum_t>1 H_b(s_t, rho) + sum_t s_t sum_k q_t(k) (-log pbar(k)),
        rho = mean_t>1 s_t,   pbar(k) = sum_t s_t q_t(k) / sum_t s_t,

    over the real steps of the batch (s_t = q(beta_t = 1) under Eq. 4: `switch_p`). With the priors
    fitted this is N H_b(rho) + S H(pbar) + sum_t s_t KL(q_t || pbar): unlike App. E's entropy it does
    not vanish when q is sure, since each segment still costs the bits that name its skill and its
    end, so it asks for fewer segments (merging the LLM's pieces) and fewer, shared skills.
    """
    real = mask.float()
    later = real.clone()
    later[:, 0] = 0
    s = switch_p * real
    rho = (s * later).sum() / later.sum().clamp_min(1)
    rho = rho.clamp(1e-6, 1 - 1e-6)
    beta_code = -(s * rho.log() + (1 - s) * (1 - rho).log()) * later
    pbar = (s.unsqueeze(-1) * q_k_probs).sum((0, 1)) / s.sum().clamp_min(1e-12)
    k_code = s * -(q_k_probs * pbar.clamp_min(1e-12).log()).sum(-1)
    return beta_code.sum() + k_code.sum()
