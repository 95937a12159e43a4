"""LISA's skill codebook (Garg et al. 2022), ROS-free: q's segment encodings quantised to K learnable skill
vectors. Its own module: the three transformers (transformers.py) only hold one."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class SkillCodebook(nn.Module):
    """K learnable skill vectors for LISA: a segment's encoding picks its nearest one.

    Vector quantisation with a commitment loss and exponential-moving-average
    codebook updates (van den Oord et al.), as LISA assigns skills. A code no
    segment has picked for a while (its moving count below `restart_below`)
    restarts at a segment encoding of the current batch (codebook restarts,
    Dhariwal et al., Jukebox, 2020): without them every segment picked one code
    from the first batch on, and LISA trained a single skill, plain BC.
    """

    def __init__(self, K: int, dim: int, decay: float = 0.99, eps: float = 1e-5, restart_below: float = 0.1):
        super().__init__()
        self.decay, self.eps, self.restart_below = decay, eps, restart_below
        self.register_buffer("codes", torch.randn(K, dim) * 0.1)
        self.register_buffer("ema_count", torch.ones(K))
        self.register_buffer("ema_sum", self.codes.clone())

    def forward(self, z, valid):  # z (N, dim), valid (N,) bool
        """(code index (N,), soft assignment (N, K) for straight-through, commitment loss summed)."""
        codes = self.codes.clone()  # the EMA update below must not touch what autograd saved
        dist = torch.cdist(z, codes) ** 2
        idx = dist.argmin(-1)
        commit = ((z - codes[idx]) ** 2).sum(-1)[valid].sum()
        if self.training and valid.any():
            with torch.no_grad():
                zv = z[valid].detach()
                onehot = F.one_hot(idx[valid], self.codes.shape[0]).type_as(z)
                self.ema_count.mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
                self.ema_sum.mul_(self.decay).add_(onehot.T @ zv, alpha=1 - self.decay)
                n = self.ema_count.sum()
                count = (self.ema_count + self.eps) / (n + self.codes.shape[0] * self.eps) * n
                self.codes.copy_(self.ema_sum / count.unsqueeze(-1))
                dead = (self.ema_count < self.restart_below).nonzero().squeeze(-1)
                if len(dead):
                    pick = zv[torch.randint(len(zv), (len(dead),), device=zv.device)]
                    self.codes[dead], self.ema_sum[dead], self.ema_count[dead] = pick, pick, 1.0
        return idx, (-dist).softmax(-1), commit
