"""Trajectories with their segmentation as padded tensor batches.

Language goes in once: every distinct goal G and annotation g is embedded by
the frozen sentence encoder into a table, and episodes carry indices into it.
The table (strings and vectors) is saved with checkpoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..contract import IMAGE_SHAPE
from ..language import shared_encoder


@dataclass
class Vocabulary:
    strings: list[str]
    vectors: np.ndarray  # (V, lang_dim) float32

    @classmethod
    def build(cls, texts, encoder=None) -> "Vocabulary":
        strings = sorted(set(texts))
        encoder = encoder or shared_encoder()
        return cls(strings, encoder.encode(strings))

    def index(self) -> dict[str, int]:
        return {s: i for i, s in enumerate(self.strings)}


@dataclass
class Episode:
    images: np.ndarray  # (T, 7, 7, 3) uint8
    directions: np.ndarray
    actions: np.ndarray
    beta_bar: np.ndarray  # (T,) bool
    g: np.ndarray  # (T,) indices into the vocabulary
    goal: int
    key: tuple

    def __len__(self):
        return len(self.actions)


def episodes(trajs, vocab: Vocabulary, initial_segmentation: bool = True) -> list[Episode]:
    """Episodes from segmented trajectories. Without the initial segmentation, beta_bar = 1 everywhere."""
    at = vocab.index()
    out = []
    for t in trajs:
        if initial_segmentation:
            if t.beta_bar is None:
                raise ValueError(f"{t.provenance.bag} episode {t.provenance.episode_id}: no segmentation attached")
            beta_bar, g = t.beta_bar.astype(bool), [at[x] for x in t.g]
        else:  # a boundary may fall anywhere, and there are no annotations (q does not read g then)
            beta_bar, g = np.ones(len(t), bool), [at[t.goal]] * len(t)
        out.append(Episode(t.images, t.directions.astype(np.int64), t.actions.astype(np.int64), beta_bar,
                           np.array(g, np.int64), at[t.goal], t.key))
    return out


def collate(eps: list[Episode], table: torch.Tensor, device="cpu") -> dict:
    """A padded batch: images (B,T,7,7,3) long, directions/actions (B,T) long, beta_bar (B,T) long,
    g (B,T,lang_dim), G (B,lang_dim), mask (B,T) bool (True on real steps)."""
    B, T = len(eps), max(len(e) for e in eps)
    images = np.zeros((B, T, *IMAGE_SHAPE), np.int64)
    directions, actions, beta_bar, g = (np.zeros((B, T), np.int64) for _ in range(4))
    mask = np.zeros((B, T), bool)
    for i, e in enumerate(eps):
        n = len(e)
        images[i, :n], directions[i, :n], actions[i, :n] = e.images, e.directions, e.actions
        beta_bar[i, :n], g[i, :n], mask[i, :n] = e.beta_bar, e.g, True
    as_t = lambda x: torch.from_numpy(x).to(device)  # noqa: E731
    g_idx = as_t(g)
    return {"images": as_t(images), "directions": as_t(directions), "actions": as_t(actions),
            "beta_bar": as_t(beta_bar), "g": table[g_idx], "G": table[torch.tensor([e.goal for e in eps], device=device)],
            "mask": as_t(mask)}
