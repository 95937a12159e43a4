"""Pieces of a demonstration and what the paper derives from them (Sec. 4.1).

A segmentation of T actions is a list of pieces (description, actions), 1 to 5
actions each, whose concatenation is the demonstration. Per step it gives
`beta_bar_t` (1 where a new piece starts) and `g_t` (the description of the
piece holding a_t).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..envs import ACTION_WORDS

MIN_PIECE, MAX_PIECE = 1, 5


@dataclass(frozen=True)
class Piece:
    description: str
    actions: tuple[int, ...]


class InvalidSegmentation(ValueError):
    """A segmentation that does not fit its demonstration; `kind` names the failure."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def check(pieces: list[Piece], actions, max_len: int | None = MAX_PIECE) -> None:
    """Raise InvalidSegmentation unless `pieces` reproduce `actions` exactly, 1 to `max_len` actions each."""
    if not pieces:
        raise InvalidSegmentation("empty", "no segments")
    for i, p in enumerate(pieces):
        if not p.description.strip():
            raise InvalidSegmentation("empty description", f"segment {i + 1} has no description")
        if len(p.actions) < MIN_PIECE or (max_len is not None and len(p.actions) > max_len):
            raise InvalidSegmentation(
                "segment length", f"segment {i + 1} ({p.description!r}) has {len(p.actions)} actions; "
                f"each segment must have {MIN_PIECE} to {max_len}")
    flat = [a for p in pieces for a in p.actions]
    actions = [int(a) for a in actions]
    if flat != actions:
        at = next((i for i, (x, y) in enumerate(zip(flat, actions)) if x != y), min(len(flat), len(actions)))
        words = lambda seq: ", ".join(ACTION_WORDS[a] for a in seq[at:at + 3]) or "nothing"  # noqa: E731
        raise InvalidSegmentation(
            "actions differ", f"the segments' actions ({len(flat)}) do not reproduce the demonstration "
            f"({len(actions)}): from action {at + 1} the segments give {words(flat)} where the demonstration "
            f"has {words(actions)}")


def beta_bar_and_g(pieces: list[Piece]) -> tuple[np.ndarray, list[str]]:
    """beta_bar (T,) bool, 1 at the first action of each piece; g (T,) the piece descriptions."""
    beta_bar, g = [], []
    for p in pieces:
        beta_bar += [True] + [False] * (len(p.actions) - 1)
        g += [p.description] * len(p.actions)
    return np.array(beta_bar, bool), g
