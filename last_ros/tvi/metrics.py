"""Step 2's measurements of a model on episodes: q's skills, action accuracy under q and under p's rollout,
segments and skill usage, and the pruning of the skill library (Sec. 4.3) that they decide."""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from ..agent.hierarchy import replay_high_level
from .data import collate
from .loss import llm_starts
from .objective import decode

if TYPE_CHECKING:
    from .config import TrainConfig


# metric names that changed, old -> new: a checkpoint or metrics.csv written before keeps the old name
RENAMED = {"segments_llm": "segments_initial"}  # the initial segmentation may be rules' or the expert's


def current_names(row: dict) -> dict:
    """A metrics row (an epoch of history, a checkpoint's "final") under today's names."""
    return {RENAMED.get(k, k): v for k, v in row.items()}


def q_skills(models, batch, method):
    """q's most likely skills: beta (B, T) long, k (B, T) long (LISA: the LLM's pieces, quantised)."""
    mask = batch["mask"]
    if method.variational:
        return decode(*models["q"](batch), batch["beta_bar"], mask, method.constraint)
    beta = llm_starts(batch["beta_bar"], mask)
    return beta.long(), models["q"].quantise_segments(batch, beta)[0].argmax(-1)


def effective_starts(k: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, T) bool: the first step, and every step whose skill differs from the step before."""
    change = torch.ones_like(mask)
    change[:, 1:] = k[:, 1:] != k[:, :-1]
    return change & mask


@torch.no_grad()
def evaluate(models, eps, table, method, cfg: TrainConfig, K: int, rollout: bool = True) -> dict:
    """Action accuracy under q and under a rollout of p, segments per trajectory, skill usage, and how
    often each level of the hierarchy ends a skill: q's beta_t = 1 per step on the demonstrations
    (`switch_q`) against p's in its rollout (`switch_p`), the first step included.

    `rollout=False` skips p (for skill usage over a whole dataset; acc_p is then not measured)."""
    models.eval()
    right_q = right_p = steps = segs = segs_init = switch_q = switch_p = 0
    usage = Counter()
    for i in range(0, len(eps), 32):
        batch = collate(eps[i:i + 32], table, cfg.device)
        mask, actions = batch["mask"], batch["actions"]
        steps += mask.sum().item()
        if not method.skills:
            hit = (models["pi"](batch).argmax(-1) == actions) & mask
            right_q += hit.sum().item()
            right_p += hit.sum().item()
            continue
        bb = batch["beta_bar"]
        beta, k = q_skills(models, batch, method)
        right_q += ((models["pi"](batch, F.one_hot(k, K).float(), beta).argmax(-1) == actions) & mask).sum().item()
        switch_q += (beta.bool() & mask).sum().item()
        if rollout:
            beta_p, k_p = replay_high_level(models["p"], batch)
            right_p += ((models["pi"](batch, F.one_hot(k_p, K).float(), beta_p).argmax(-1) == actions)
                        & mask).sum().item()
            switch_p += (beta_p.bool() & mask).sum().item()
        # A segment starts where the skill changes: a switch back to the same skill
        # costs no code (its MDL term equals staying) and continues the segment.
        starts = effective_starts(k, mask)
        segs += starts.sum().item()
        segs_init += llm_starts(bb, mask).sum().item()
        usage.update(k[starts].tolist())
    models.train()
    n = max(len(eps), 1)
    # BC has no skills: acc_q = acc_p = pi's accuracy, and no segments to count.
    out = {"acc_q": right_q / max(steps, 1), "acc_p": right_p / max(steps, 1), "usage": dict(usage)}
    if method.skills:
        out.update(segments=segs / n, segments_initial=segs_init / n, skills_used=len(usage), switch_q=switch_q / max(steps, 1))
        if rollout:
            out["switch_p"] = switch_p / max(steps, 1)
    return out


def prune(models, eps, table, method, cfg: TrainConfig) -> tuple[dict, dict, dict]:
    """(q's statistics over `eps`, skill usage, kept skills): the skills that start at least
    `prune_threshold` of q's segments (Sec. 4.3), most used first."""
    if not method.skills:
        return {}, {}, {}
    final = evaluate(models, eps, table, method, cfg, cfg.K, rollout=False)
    usage = final["usage"]
    total = sum(usage.values()) or 1
    kept = {int(k): n for k, n in sorted(usage.items(), key=lambda kv: -kv[1]) if n / total >= cfg.prune_threshold}
    return final, usage, kept


@torch.no_grad()
def infer_skills(models, eps, table, method, K: int, device=None) -> list[tuple]:
    """Per episode, q's most likely (beta, k) under the constraint, as numpy arrays (on the models' and
    the table's device unless told)."""
    device = device or table.device
    models.eval()
    out = []
    for i in range(0, len(eps), 32):
        chunk = eps[i:i + 32]
        beta, k = q_skills(models, collate(chunk, table, device), method)
        out += [(beta[j, :len(e)].cpu().numpy(), k[j, :len(e)].cpu().numpy()) for j, e in enumerate(chunk)]
    models.train()
    return out
