"""The three transformers of LAST (paper Sec. 4.5, App. C), ROS-free.

    q   VariationalEncoder  q(beta_t, k_t | o_:T, a_:T, beta_bar_t, g_:T, G)   bidirectional
    p   CausalEncoder       p(beta_t, k_t | o_:t, a_:t-1, k_:t-1, G)           causal: the high-level policy
    pi  Policy              pi(a_t | o_:t, k_t, G)                              causal: the low-level policy

Each step's modalities are encoded to `d_modality` each (App. C), concatenated,
projected to `d_model` and fed to a transformer. BabyAI's 7x7x3 grid holds
object, colour and state indices, not pixels, so the grid encoder embeds each
cell channel instead of convolving. Heads are Linear -> ReLU -> Linear, as in
App. C; the Gumbel-softmax sampling lives in last_ros/tvi/objective.py.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

N_OBJECTS, N_COLOURS, N_STATES, N_DIRECTIONS = 11, 6, 3, 4  # minigrid's index ranges


@dataclass
class ModelConfig:
    d_modality: int = 64  # width of each modality's encoding
    d_model: int = 128  # transformer width
    n_layers: int = 2
    n_heads: int = 4
    dropout: float = 0.0
    K: int = 100  # size of the skill library
    n_actions: int = 7
    lang_dim: int = 384  # the sentence encoder's width
    max_len: int = 512  # longest trajectory (BabyAI training demos: 293)
    d_cell: int = 8  # embedding width per grid cell channel
    # q's beta logits are multiplied by this. The paper is silent; the authors' code uses 0.01,
    # which keeps q(beta) soft so that the MDL term (an entropy) keeps a gradient.
    beta_logit_scale: float = 1.0

    @classmethod
    def paper(cls, **overrides) -> "ModelConfig":
        """The paper's size: 256-d per modality, 512-d, 3 layers, 8 heads (App. C, Table 4)."""
        return cls(**{"d_modality": 256, "d_model": 512, "n_layers": 3, "n_heads": 8, **overrides})

    def to_dict(self) -> dict:
        return asdict(self)


class GridEncoder(nn.Module):
    """o_t: the 7x7 grid (an embedding per cell channel) and the agent's direction."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.object = nn.Embedding(N_OBJECTS, cfg.d_cell)
        self.colour = nn.Embedding(N_COLOURS, cfg.d_cell)
        self.state = nn.Embedding(N_STATES, cfg.d_cell)
        self.direction = nn.Embedding(N_DIRECTIONS, cfg.d_modality)
        self.proj = nn.Linear(49 * 3 * cfg.d_cell, cfg.d_modality)

    def forward(self, images, directions):  # (B, T, 7, 7, 3) long, (B, T) long
        cells = torch.cat([self.object(images[..., 0]), self.colour(images[..., 1]), self.state(images[..., 2])], -1)
        return torch.tanh(self.proj(cells.flatten(2)) + self.direction(directions))


class Trunk(nn.Module):
    """Concatenated modality encodings -> d_model -> transformer (causal or not) -> (B, T, d_model)."""

    def __init__(self, cfg: ModelConfig, n_inputs: int, causal: bool):
        super().__init__()
        self.causal = causal
        self.inp = nn.Linear(n_inputs * cfg.d_modality, cfg.d_model)
        self.pos = nn.Embedding(cfg.max_len, cfg.d_model)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, 4 * cfg.d_model, cfg.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(self, parts: list[torch.Tensor], mask: torch.Tensor):  # mask (B, T) bool, True = real step
        x = self.inp(torch.cat(parts, -1))
        T = x.shape[1]
        x = x + self.pos(torch.arange(T, device=x.device))
        attn = nn.Transformer.generate_square_subsequent_mask(T, device=x.device, dtype=x.dtype) if self.causal else None
        # Padding is only ever at the end; a causal step never attends to it, so only q needs the key mask.
        pad = None if self.causal else ~mask
        return self.norm(self.blocks(x, mask=attn, src_key_padding_mask=pad, is_causal=self.causal))


def head(d_in: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_in), nn.ReLU(), nn.Linear(d_in, d_out))


class _Net(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = GridEncoder(cfg)
        self.goal = nn.Linear(cfg.lang_dim, cfg.d_modality)  # G, from the frozen sentence encoder

    def encode_goal(self, G, T):  # (B, lang_dim) -> (B, T, d_modality)
        return torch.tanh(self.goal(G)).unsqueeze(1).expand(-1, T, -1)


class SkillCodebook(nn.Module):
    """K learnable skill vectors for LISA: a segment's encoding picks its nearest one.

    Vector quantisation with a commitment loss and exponential-moving-average
    codebook updates (van den Oord et al.), as LISA assigns skills.
    """

    def __init__(self, K: int, dim: int, decay: float = 0.99, eps: float = 1e-5):
        super().__init__()
        self.decay, self.eps = decay, eps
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
                onehot = F.one_hot(idx[valid], self.codes.shape[0]).type_as(z)
                self.ema_count.mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
                self.ema_sum.mul_(self.decay).add_(onehot.T @ z[valid].detach(), alpha=1 - self.decay)
                n = self.ema_count.sum()
                count = (self.ema_count + self.eps) / (n + self.codes.shape[0] * self.eps) * n
                self.codes.copy_(self.ema_sum / count.unsqueeze(-1))
        return idx, (-dist).softmax(-1), commit


class VariationalEncoder(_Net):
    """q: sees the whole trajectory, its actions, the LLM's beta_bar and annotations g.

    With `codebook` (LISA) its features also quantise each LLM segment to a skill.
    """

    def __init__(self, cfg: ModelConfig, use_g: bool = True, codebook: bool = False):
        super().__init__(cfg)
        self.use_g = use_g
        self.action = nn.Embedding(cfg.n_actions, cfg.d_modality)
        self.beta_bar = nn.Linear(2, cfg.d_modality)  # the two-dimensional boundary variable (App. C)
        self.g = nn.Linear(cfg.lang_dim, cfg.d_modality) if use_g else None
        self.trunk = Trunk(cfg, 4 + use_g, causal=False)
        self.beta_head = head(cfg.d_model, 2)
        self.k_head = head(cfg.d_model, cfg.K)
        self.codebook = SkillCodebook(cfg.K, cfg.d_model) if codebook else None

    def forward(self, batch):
        h = self.features(batch)
        return self.beta_head(h) * self.cfg.beta_logit_scale, self.k_head(h)

    def quantise_segments(self, batch, starts):
        """LISA: one skill per segment (starts (B, T) bool), from the mean of q's features over it.

        Returns k (B, T, K): one-hot forward, the soft code assignment's
        gradient backward (straight-through), and the commitment loss.
        """
        h = self.features(batch)
        B, T, D = h.shape
        mask = batch["mask"]
        seg = starts.long().cumsum(1) - 1  # segment index of each step
        S = int(seg.max()) + 1
        weight = mask.float().unsqueeze(-1)
        z = torch.zeros(B, S, D, device=h.device, dtype=h.dtype).scatter_add(1, seg.unsqueeze(-1).expand(-1, -1, D),
                                                                              h * weight)
        count = torch.zeros(B, S, device=h.device).scatter_add(1, seg, mask.float())
        z = z / count.clamp_min(1).unsqueeze(-1)
        idx, soft, commit = self.codebook(z.reshape(B * S, D), (count > 0).reshape(-1))
        hard = F.one_hot(idx, self.cfg.K).type_as(soft)
        k_seg = (hard + soft - soft.detach()).reshape(B, S, -1)
        return k_seg.gather(1, seg.unsqueeze(-1).expand(-1, -1, self.cfg.K)), commit

    def features(self, batch):
        T = batch["actions"].shape[1]
        bb = F.one_hot(batch["beta_bar"].long(), 2).float()
        parts = [self.grid(batch["images"], batch["directions"]), torch.tanh(self.action(batch["actions"])),
                 torch.tanh(self.beta_bar(bb)), self.encode_goal(batch["G"], T)]
        if self.use_g:
            parts.append(torch.tanh(self.g(batch["g"])))
        return self.trunk(parts, batch["mask"])


class CausalEncoder(_Net):
    """p: the high-level policy; at step t it sees o_:t, a_:t-1, k_:t-1 and G, never g or the future."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.prev_action = nn.Embedding(cfg.n_actions + 1, cfg.d_modality)  # index n_actions: none yet
        self.prev_skill = nn.Linear(cfg.K + 1, cfg.d_modality)  # one-hot k_t-1; the last slot: none yet
        self.trunk = Trunk(cfg, 4, causal=True)
        self.beta_head = head(cfg.d_model, 2)
        self.k_head = head(cfg.d_model, cfg.K)

    def forward(self, batch, k_prev):  # k_prev (B, T, K+1): one-hot k_t-1, (soft under straight-through)
        T = batch["actions"].shape[1]
        a_prev = shift_right(batch["actions"], self.cfg.n_actions)
        parts = [self.grid(batch["images"], batch["directions"]), torch.tanh(self.prev_action(a_prev)),
                 torch.tanh(self.prev_skill(k_prev)), self.encode_goal(batch["G"], T)]
        h = self.trunk(parts, batch["mask"])
        return self.beta_head(h), self.k_head(h)


class Policy(_Net):
    """pi: the low-level policy pi(a_t | o_:t, k_t, G); with `use_skills=False` it is plain BC."""

    def __init__(self, cfg: ModelConfig, use_skills: bool = True):
        super().__init__(cfg)
        self.use_skills = use_skills
        self.skill = nn.Linear(cfg.K, cfg.d_modality) if use_skills else None
        self.trunk = Trunk(cfg, 2 + use_skills, causal=True)
        self.action_head = head(cfg.d_model, cfg.n_actions)

    def forward(self, batch, k=None):  # k (B, T, K): one-hot k_t
        T = batch["actions"].shape[1]
        parts = [self.grid(batch["images"], batch["directions"]), self.encode_goal(batch["G"], T)]
        if self.use_skills:
            parts.append(torch.tanh(self.skill(k)))
        return self.action_head(self.trunk(parts, batch["mask"]))


def shift_right(x: torch.Tensor, fill) -> torch.Tensor:
    """x_t-1 at position t along dim 1; `fill` at t = 0."""
    first = torch.full_like(x[:, :1], fill)
    return torch.cat([first, x[:, :-1]], 1)


class Stepper:
    """Runs a causal net (p or pi) one step at a time, as the nodes do, with the batch forward's result.

    Each step appends its inputs and runs the net over the episode so far,
    returning the outputs at the new step; causality makes that equal to the
    batch forward pass (tests/test_tvi.py checks it). O(t) per step. Past
    `max_len` steps the history is a sliding window of the last max_len steps.
    """

    def __init__(self, net: nn.Module, goal: torch.Tensor):  # goal: (lang_dim,) the embedded G
        self.net, self.goal = net, goal.reshape(1, -1)
        self.reset()

    def reset(self):
        self.images, self.directions, self.actions, self.extra = [], [], [], []

    @torch.no_grad()
    def step(self, image, direction: int, extra: torch.Tensor | None = None):
        """Outputs at this step. `extra`: pi's one-hot k_t (K,), or p's one-hot k_t-1 (K+1,)."""
        device = self.goal.device
        self.images.append(torch.as_tensor(image, dtype=torch.long, device=device))
        self.directions.append(int(direction))
        self.actions.append(0)  # a_t is not known yet; no step before it reads it
        if extra is not None:
            self.extra.append(extra.to(device))
        n = self.net.cfg.max_len
        batch = {"images": torch.stack(self.images[-n:])[None],
                 "directions": torch.tensor(self.directions[-n:], device=device)[None],
                 "actions": torch.tensor(self.actions[-n:], device=device)[None],
                 "G": self.goal, "mask": torch.ones(1, len(self.images[-n:]), dtype=torch.bool, device=device)}
        if isinstance(self.net, CausalEncoder):
            beta, k = self.net(batch, torch.stack(self.extra[-n:])[None])
            return beta[0, -1], k[0, -1]
        skill = torch.stack(self.extra[-n:])[None] if self.net.use_skills else None
        return self.net(batch, skill)[0, -1]

    def taken(self, action: int) -> None:
        """Record the action taken at the last step (p reads it as a_t-1 from the next step on)."""
        self.actions[-1] = int(action)
