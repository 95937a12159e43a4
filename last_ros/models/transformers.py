"""The three transformers of LAST (paper Sec. 4.5, App. C), ROS-free.

    q   VariationalEncoder  q(beta_t, k_t | o_:T, a_:T, beta_bar_t, g_:T, G)   bidirectional
    p   CausalEncoder       p(beta_t, k_t | o_:t, a_:t-1, k_:t-1, G)           causal: the high-level policy
    pi  Policy              pi(a_t | o_:t, k_t, G)                              causal: the low-level policy

Each step's modalities are encoded to `d_modality` each (App. C), concatenated,
projected to `d_model` and fed to a transformer. BabyAI's 7x7x3 grid holds
object, colour and state indices, not pixels, so the grid encoder embeds each
cell channel instead of convolving. Heads are Linear -> ReLU -> Linear, as in
App. C; the Gumbel-softmax sampling lives in last_ros/tvi/objective.py.

The transformer blocks are written out (nanoGPT-style) so that the causal nets
can run one step at a time with a cache of past keys and values (`KVCache`,
`Trunk.step`), for B episodes of different lengths at once, with the batch
forward pass's result. Positions are rotary (RoPE, Su et al. 2021): attention
depends on the distance between two steps, and there is no learned position
table to index past. Causal attention spans the last `window` steps, in
training and online alike: a step of an episode longer than any demonstration
(BabyAI allows up to 3,456) attends to the `window` steps before it, which
keeps each step's cost flat and is exactly what the batch forward pass with
the same banded mask computes. Training sets the window to its longest
episode, so it never cuts one, and online no step meets a distance between
steps that training did not.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..contract import CELL_VALUES
from .codebook import SkillCodebook

N_OBJECTS, N_COLOURS, N_STATES = CELL_VALUES  # minigrid's index ranges
N_DIRECTIONS = 4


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
    # Causal attention span in steps (a step sees itself and the window - 1 before it). Training sets
    # it to the longest demonstration (BabyAI's default set: 293): training sees every episode whole,
    # and a longer episode online attends only to distances training saw.
    window: int = 512
    d_cell: int = 8  # embedding width per grid cell channel
    # q's beta logits are multiplied by this. The paper is silent; the authors' code uses 0.01,
    # which keeps q(beta) soft so that the MDL term (an entropy) keeps a gradient.
    beta_logit_scale: float = 1.0
    # What pi attends to: "episode", o_:t (the paper's pi(a_t | o_:t, k_t, G)), or "skill", the steps
    # since the skill in force began (beta = 1), as the option policies of CompILE and LOVE: then the skill
    # is the only carrier of intent across its boundary. BC has no skills: always "episode".
    pi_history: str = "episode"
    # Whether pi reads the goal G. False: G in p only (pi(a_t | o_:t, k_t)), so what pi needs of the mission
    # must come through the skill p chose, and a held skill cannot be pulled toward the mission by G. BC has
    # no skills: it always reads G.
    pi_goal: bool = True

    @classmethod
    def paper(cls, **overrides) -> "ModelConfig":
        """The paper's size: 256-d per modality, 512-d, 3 layers, 8 heads (App. C, Table 4)."""
        return cls(**{"d_modality": 256, "d_model": 512, "n_layers": 3, "n_heads": 8, **overrides})

    def to_dict(self) -> dict:
        return asdict(self)


class GridEncoder(nn.Module):
    """o_t: the 7x7 grid (an embedding per cell channel) and the agent's direction.

    The map is proj(the 147 cell-channel embeddings, concatenated), computed as its equal, a sum over
    the cells of (E_c W_pc^T)[value]: a table of (11 + 6 + 3) x 49 rows read by a one-hot matmul. Written
    out, the 1,176-wide activation and the embeddings' backward were a fifth of a training step at the
    default size; the table is the same parameters, equal within float rounding (tests/test_tvi.py).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.object = nn.Embedding(N_OBJECTS, cfg.d_cell)
        self.colour = nn.Embedding(N_COLOURS, cfg.d_cell)
        self.state = nn.Embedding(N_STATES, cfg.d_cell)
        self.direction = nn.Embedding(N_DIRECTIONS, cfg.d_modality)
        self.proj = nn.Linear(49 * 3 * cfg.d_cell, cfg.d_modality)
        # row of value v of channel c in cell p: (first value of c + v) * 49 + p
        first = torch.tensor([0, N_OBJECTS, N_OBJECTS + N_COLOURS])
        self.register_buffer("row_of_zero", first[None, :] * 49 + torch.arange(49)[:, None], persistent=False)

    def table(self) -> torch.Tensor:
        """(20 * 49, d_modality): the row of (value v of channel c, cell p) is E_c[v] W_pc^T, all in one
        matmul of the three embeddings as one block-diagonal (20, 3 d_cell) matrix."""
        d = self.proj.out_features
        cells = torch.block_diag(self.object.weight, self.colour.weight, self.state.weight)  # (20, 3 d_cell)
        W = self.proj.weight.view(d, 49, -1).permute(2, 1, 0).reshape(cells.shape[1], -1)  # (3 d_cell, 49 d)
        return (cells @ W).view(-1, d)

    def forward(self, images, directions):  # (B, T, 7, 7, 3) long, (B, T) long
        rows = (self.row_of_zero + 49 * images.flatten(-3, -2)).flatten(-2)  # (B, T, 147)
        table = self.table()
        onehot = torch.zeros(*rows.shape[:-1], table.shape[0], dtype=table.dtype, device=rows.device)
        return torch.tanh(onehot.scatter_(-1, rows, 1.0) @ table + self.proj.bias + self.direction(directions))

    def written_out(self, images, directions):
        """The same map as App. C's modality encoder reads, written out (what `forward` computed before issue
        41): for the tests and bench/train_throughput.py, which hold the two equal and time them."""
        cells = torch.cat([self.object(images[..., 0]), self.colour(images[..., 1]), self.state(images[..., 2])], -1)
        return torch.tanh(self.proj(cells.flatten(2)) + self.direction(directions))


def rotary_angles(pos: torch.Tensor, hs: int, dtype, per_episode: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """cos and sin of pos * theta_i (RoPE), once for every layer and head: (T, hs/2) for the positions
    (T,) of a batch forward, or (B, 1, 1, hs/2) for one step of each of B episodes (`per_episode`).

    Computed in float64: positions run into the thousands online, where float32 angles lose digits.
    """
    inv = 10000.0 ** (-torch.arange(0, hs, 2, device=pos.device, dtype=torch.float64) / hs)  # (hs/2,)
    ang = pos.to(torch.float64).unsqueeze(-1) * inv
    if per_episode:
        ang = ang[:, None, None, :]
    return ang.cos().to(dtype), ang.sin().to(dtype)


def rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate each (i, i + hs/2) pair of x's last dim (B, nh, T, hs) by its angle (GPT-NeoX layout)."""
    half = x.shape[-1] // 2
    x1, x2 = x[..., :half], x[..., half:]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], -1)


class SelfAttention(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        assert cfg.d_model % cfg.n_heads == 0 and (cfg.d_model // cfg.n_heads) % 2 == 0
        self.n_heads, self.dropout = cfg.n_heads, cfg.dropout
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)

    def heads(self, x, rope):  # (B, T, d) -> q, k, v (B, nh, T, hs), q and k rotated to their positions
        B, T, d = x.shape
        q, k, v = (t.view(B, T, self.n_heads, d // self.n_heads).transpose(1, 2) for t in self.qkv(x).split(d, -1))
        return rotary(q, *rope), rotary(k, *rope), v

    def forward(self, x, rope, mask=None, is_causal=False):  # mask (T, T) or (B, 1, 1, T) bool, True = attend
        q, k, v = self.heads(x, rope)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.proj(y.transpose(1, 2).reshape(x.shape))  # (B, T, d)

    def step(self, x, rope, past_k, past_v, slot, valid):
        """One new step per episode: x (B, 1, d) at the positions of `rope`; its key and value go into the
        cache (past_k, past_v: (B, nh, window, hs), row `slot` (B,)), then it attends to the `valid` (B, n)
        entries of the cache."""
        q, k, v = self.heads(x, rope)
        rows = torch.arange(x.shape[0], device=x.device)
        past_k[rows, :, slot] = k[:, :, 0]
        past_v[rows, :, slot] = v[:, :, 0]
        n = valid.shape[1]
        y = F.scaled_dot_product_attention(q, past_k[:, :, :n], past_v[:, :, :n], attn_mask=valid[:, None, None, :])
        return self.proj(y.transpose(1, 2).reshape(x.shape))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(ln(x)), then x + mlp(ln(x))."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.d_model), nn.LayerNorm(cfg.d_model)
        self.attn = SelfAttention(cfg)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, 4 * cfg.d_model), nn.GELU(),
                                 nn.Linear(4 * cfg.d_model, cfg.d_model), nn.Dropout(cfg.dropout))

    def forward(self, x, rope, mask=None, is_causal=False):
        x = x + self.attn(self.ln1(x), rope, mask, is_causal)
        return x + self.mlp(self.ln2(x))

    def step(self, x, rope, past_k, past_v, slot, valid):
        x = x + self.attn.step(self.ln1(x), rope, past_k, past_v, slot, valid)
        return x + self.mlp(self.ln2(x))


class KVCache:
    """Past keys and values of one causal trunk for B episodes, each its own length.

    Each episode keeps a ring of `window` steps: step t goes to row t % window,
    overwriting step t - window. Keys carry their rotary positions and
    attention does not care about order, so the ring needs no shifting.
    """

    def __init__(self, trunk: "Trunk", batch: int, device=None, dtype=torch.float32):
        cfg = trunk.cfg
        shape = (cfg.n_layers, batch, cfg.n_heads, cfg.window, cfg.d_model // cfg.n_heads)
        device = device or next(trunk.parameters()).device
        self.k = torch.zeros(shape, device=device, dtype=dtype)
        self.v = torch.zeros(shape, device=device, dtype=dtype)
        self.length = torch.zeros(batch, dtype=torch.long, device=device)  # steps seen per episode

    def reset(self, index) -> None:
        """Episodes `index` start again (nothing before their next step)."""
        self.length[index] = 0


class Trunk(nn.Module):
    """Concatenated modality encodings -> d_model -> transformer blocks (causal or not) -> (B, T, d_model)."""

    def __init__(self, cfg: ModelConfig, n_inputs: int, causal: bool):
        super().__init__()
        self.cfg, self.causal = cfg, causal
        self.head_size = cfg.d_model // cfg.n_heads
        self.inp = nn.Linear(n_inputs * cfg.d_modality, cfg.d_model)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(self, x: torch.Tensor, mask: torch.Tensor, starts: torch.Tensor | None = None):
        """x (B, T, n_inputs * d_modality); mask (B, T) bool; `starts` (B, T) bool (causal only): step i
        sees only the steps since the last start at or before it (a segment), as `step` after a `reset`."""
        x = self.inp(x)
        T = x.shape[1]
        pos = torch.arange(T, device=x.device)
        if not self.causal:  # q: every real step, both directions
            attn, is_causal = mask[:, None, None, :], False  # (B, 1, 1, T)
        elif starts is None and T <= self.cfg.window:  # the whole prefix: the fused causal kernel
            attn, is_causal = None, True
        else:  # a band: step i sees steps i - window + 1 .. i (of its own segment, with `starts`)
            i, j = pos[:, None], pos[None, :]
            attn, is_causal = (j <= i) & (j > i - self.cfg.window), False
            if starts is not None:
                seg = starts.long().cumsum(1)  # (B, T) segment index of each step
                attn = attn & (seg[:, :, None] == seg[:, None, :])[:, None]  # (B, 1, T, T)
        # Padding is only ever at the end; a causal step never attends to it, so only q needs the key mask.
        rope = rotary_angles(pos, self.head_size, x.dtype)
        for block in self.blocks:
            x = block(x, rope, attn, is_causal)
        return self.norm(x)

    def step(self, x: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """One new step for each of the cache's B episodes: x (B, n_inputs * d_modality) -> (B, d_model)."""
        assert self.causal, "only a causal trunk runs step by step"
        W = self.cfg.window
        pos = cache.length  # (B,) this step's index in its episode
        n = min(W, int(pos.max()) + 1)  # ring rows in use by any episode
        valid = torch.arange(n, device=x.device)[None, :] < (pos + 1).clamp(max=W)[:, None]  # (B, n)
        h, slot = self.inp(x).unsqueeze(1), pos % W  # (B, 1, d)
        rope = rotary_angles(pos, self.head_size, h.dtype, per_episode=True)
        for layer, block in enumerate(self.blocks):
            h = block.step(h, rope, cache.k[layer], cache.v[layer], slot, valid)
        cache.length = pos + 1
        return self.norm(h[:, 0])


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
        return self.trunk(torch.cat(parts, -1), batch["mask"])


class CausalEncoder(_Net):
    """p: the high-level policy; at step t it sees o_:t, a_:t-1, k_:t-1 and G, never g or the future."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.prev_action = nn.Embedding(cfg.n_actions + 1, cfg.d_modality)  # index n_actions: none yet
        self.prev_skill = nn.Linear(cfg.K + 1, cfg.d_modality)  # one-hot k_t-1; the last slot: none yet
        self.trunk = Trunk(cfg, 4, causal=True)
        self.beta_head = head(cfg.d_model, 2)
        self.k_head = head(cfg.d_model, cfg.K)

    def embed(self, images, directions, a_prev, k_prev, G):  # (B, T, ...) -> (B, T, 4 * d_modality)
        return torch.cat([self.grid(images, directions), torch.tanh(self.prev_action(a_prev)),
                          torch.tanh(self.prev_skill(k_prev)), self.encode_goal(G, images.shape[1])], -1)

    def forward(self, batch, k_prev):  # k_prev (B, T, K+1): one-hot k_t-1, (soft under straight-through)
        return self.heads(self.features(batch, k_prev))

    def features(self, batch, k_prev):  # -> (B, T, d_model): the trunk's state h_t, what the heads read
        a_prev = shift_right(batch["actions"], self.cfg.n_actions)
        return self.trunk(self.embed(batch["images"], batch["directions"], a_prev, k_prev, batch["G"]), batch["mask"])

    def heads(self, h):  # h (..., d_model) -> beta logits (..., 2), k logits (..., K)
        return self.beta_head(h), self.k_head(h)

    def step(self, cache: KVCache, image, direction, a_prev, k_prev, G):
        """One step of B episodes: image (B, 7, 7, 3), direction (B,), a_prev (B,) (n_actions: none yet),
        k_prev (B, K+1), G (B, lang_dim) -> beta logits (B, 2), k logits (B, K)."""
        x = self.embed(image[:, None], direction[:, None], a_prev[:, None], k_prev[:, None], G)
        return self.heads(self.trunk.step(x[:, 0], cache))


class Policy(_Net):
    """pi: the low-level policy pi(a_t | o_:t, k_t, G); with `use_skills=False` it is plain BC, with
    cfg.pi_goal False it is pi(a_t | o_:t, k_t) (its goal layer then unused)."""

    def __init__(self, cfg: ModelConfig, use_skills: bool = True):
        super().__init__(cfg)
        if cfg.pi_history not in ("episode", "skill"):
            raise ValueError(f"pi_history {cfg.pi_history!r}: expected 'episode' or 'skill'")
        if not (use_skills or cfg.pi_goal):
            raise ValueError("pi_goal False: a policy without skills (BC) must read the goal")
        self.use_skills, self.use_goal = use_skills, cfg.pi_goal
        self.skill = nn.Linear(cfg.K, cfg.d_modality) if use_skills else None
        self.trunk = Trunk(cfg, 1 + self.use_goal + use_skills, causal=True)
        self.action_head = head(cfg.d_model, cfg.n_actions)

    def embed(self, images, directions, G, k=None):  # (B, T, ...) -> (B, T, n_inputs * d_modality)
        parts = [self.grid(images, directions)]
        if self.use_goal:
            parts.append(self.encode_goal(G, images.shape[1]))
        if self.use_skills:
            parts.append(torch.tanh(self.skill(k)))
        return torch.cat(parts, -1)

    @property
    def skill_scoped(self) -> bool:
        """pi attends only to the steps since its skill began (ModelConfig.pi_history)."""
        return self.use_skills and self.cfg.pi_history == "skill"

    def forward(self, batch, k=None, beta=None):  # k (B, T, K): one-hot k_t; beta (B, T): a skill starts at t
        return self.action_head(self.features(batch, k, beta))

    def features(self, batch, k=None, beta=None):  # -> (B, T, d_model): the trunk's state, what the head reads
        if self.skill_scoped and beta is None:
            raise ValueError("a skill-scoped pi needs beta, the steps where each skill begins")
        starts = beta.detach().bool() if self.skill_scoped else None  # where attention restarts, no gradient
        return self.trunk(self.embed(batch["images"], batch["directions"], batch["G"], k), batch["mask"], starts)

    def step(self, cache: KVCache, image, direction, G, k=None, beta=None):
        """One step of B episodes: k (B, K) one-hot k_t (ignored by BC) -> action logits (B, n_actions).
        A skill-scoped pi forgets the episodes whose `beta` (B,) bool starts a skill at this step: rotary
        positions make attention depend on distances only, so this equals the batch pass's segment mask."""
        if self.skill_scoped:
            if beta is None:
                raise ValueError("a skill-scoped pi needs beta, the steps where each skill begins")
            cache.reset(beta.to(cache.length.device).bool())
        x = self.embed(image[:, None], direction[:, None], G, None if k is None else k[:, None])
        return self.action_head(self.trunk.step(x[:, 0], cache))


def shift_right(x: torch.Tensor, fill) -> torch.Tensor:
    """x_t-1 at position t along dim 1; `fill` at t = 0."""
    first = torch.full_like(x[:, :1], fill)
    return torch.cat([first, x[:, :-1]], 1)


def previous_skill(k: torch.Tensor) -> torch.Tensor:
    """k_t-1 as p's input: (B, T, K+1), the last slot marking 'no skill yet' at t = 1."""
    B, T, K = k.shape
    none = torch.zeros(B, 1, K + 1, device=k.device, dtype=k.dtype)
    none[..., K] = 1
    return torch.cat([none, F.pad(k[:, :-1], (0, 1))], 1)
