"""Step 2's loss: the objective of one batch under a Method (paper Eq. 3-4, Sec. 4.3, App. E), on top of
the terms in objective.py. BC, LOVE, LISA and LAST's ablations are Method flags here, not other code."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..models.transformers import previous_skill
from .objective import (
    kl_beta,
    kl_k,
    love_compression,
    mdl_loss,
    mdl_prior,
    policy_nll,
    sample_skills,
    switch_probability,
)

if TYPE_CHECKING:
    from .config import TrainConfig


LISA_COMMITMENT = 0.25  # the VQ commitment weight


def llm_starts(beta_bar: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, T) bool: where the LLM's pieces start (and the first step)."""
    starts = beta_bar.bool().clone()
    starts[:, 0] = True
    return starts & mask


def gumbel_temperature(cfg: TrainConfig, epoch: int, span: int | None = None) -> float:
    """The Gumbel-softmax temperature of `epoch` (0-based): --tau, or with --tau-final the geometric
    schedule from --tau to --tau-final over `span` epochs (default --epochs; Jang et al., 2017, anneal it
    so the relaxed samples approach the discrete ones as training settles), --tau-final past them."""
    span = span or cfg.epochs
    if not cfg.tau_final or span == 1:
        return cfg.tau
    return cfg.tau * (cfg.tau_final / cfg.tau) ** (min(epoch, span - 1) / (span - 1))


def losses(models, batch, method, cfg: TrainConfig, compress: bool, tau: float | None = None) -> tuple[torch.Tensor, dict]:
    """The training loss of one batch, normalised per step, and its terms for the logs; `tau` is this
    epoch's Gumbel temperature (default --tau)."""
    mask, actions = batch["mask"], batch["actions"]
    n = mask.sum().clamp_min(1)
    if not method.skills:  # BC: the same policy network, no skills
        nll = policy_nll(models["pi"](batch), actions, mask)
        return nll / n, {"nll": nll.item() / n.item()}
    beta_bar = batch["beta_bar"]
    if method.variational:
        q_beta, q_k = models["q"](batch)
        beta, k = sample_skills(q_beta, q_k, beta_bar, mask, cfg.tau if tau is None else tau, method.constraint)
        switch_p = switch_probability(q_beta, beta_bar, mask, method.constraint)
    else:  # LISA: the LLM's segments are the skills, each quantised to its nearest skill vector
        beta = llm_starts(beta_bar, mask)
        switch_p = beta.float()
        k, commit = models["q"].quantise_segments(batch, beta)
    k_prev = previous_skill(k)
    p_beta, p_k = models["p"](batch, k_prev)
    nll = policy_nll(models["pi"](batch, k, beta), actions, mask)
    if method.variational:
        klb = kl_beta(q_beta, p_beta, beta_bar, mask, method.constraint)
        klk = kl_k(q_k, p_k, switch_p, mask)
        loss = nll + cfg.kl_weight * (klb + klk)
    else:  # LISA's high-level policy learns the segments' skills and boundaries by cross-entropy
        free = mask.clone()
        free[:, 0] = False
        klb = (F.cross_entropy(p_beta.transpose(1, 2), beta_bar.long(), reduction="none") * free).sum()
        klk = (F.cross_entropy(p_k.transpose(1, 2), k.argmax(-1).detach(), reduction="none") * switch_p).sum()
        loss = nll + klb + klk + LISA_COMMITMENT * commit
    # LISA's p terms are cross-entropies to the LLM's boundaries and the quantised skills, not KLs.
    names = ("kl_beta", "kl_k") if method.variational else ("ce_beta", "ce_k")
    terms = {"nll": nll.item() / n.item(), names[0]: klb.item() / n.item(), names[1]: klk.item() / n.item()}
    compression = cfg.compression or method.compression
    if compression and method.variational:  # (never for LISA, whose q has no distribution to compress)
        with torch.set_grad_enabled(compress and torch.is_grad_enabled()):
            q_probs = q_k.softmax(-1)
            comp = {"mdl": lambda: mdl_loss(q_probs, switch_p, k_prev[..., :-1].detach(), mask),
                    "mdl-prior": lambda: mdl_prior(q_probs, switch_p, mask),
                    "love": lambda: love_compression(q_probs, beta, mask)}[compression]()
        if compress:  # during warm-up lambda = 0 and no compression gradient reaches q
            loss = loss + cfg.lam * comp
        terms[compression] = comp.item() / n.item()
    return loss / n, terms


class Objective(nn.Module):
    """The networks and `losses` as one module, so DistributedDataParallel can wrap a single forward."""

    def __init__(self, models, method, cfg):
        super().__init__()
        self.models, self.method, self.cfg = models, method, cfg

    def forward(self, batch, compress: bool, tau: float):
        return losses(self.models, batch, self.method, self.cfg, compress, tau)
