"""BabyAI environments through gymnasium and minigrid: factory, vocabulary, steps.

ROS-free. One `Step` type carries what an observation message carries, so the
bridge node and in-process code produce the same thing from the same env.
"""

from __future__ import annotations

import contextlib
import difflib
import io
from dataclasses import dataclass

import numpy as np

# minigrid's action ids, in its order, and the words an annotator sees
# (paper App. B writes actions in words).
ACTION_NAMES = ("left", "right", "forward", "pickup", "drop", "toggle", "done")
ACTION_WORDS = ("turn left", "turn right", "move forward", "pick up", "drop", "toggle", "done")
NUM_ACTIONS = len(ACTION_NAMES)
DONE = ACTION_NAMES.index("done")

VIEW = 7  # the agent's partial view is VIEW x VIEW cells
IMAGE_SHAPE = (VIEW, VIEW, 3)  # object, colour, state indices per cell


class UnknownLevelError(ValueError):
    """A level id that gymnasium does not know, or that is not a BabyAI level."""


def babyai_levels() -> list[str]:
    """Every BabyAI id registered with gymnasium (importing minigrid registers them)."""
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the BabyAI-* ids)

    return sorted(k for k in gym.registry if k.startswith("BabyAI-"))


def check_level(level: str) -> str:
    """Return `level` if it is a registered BabyAI id, else raise UnknownLevelError."""
    known = babyai_levels()
    if level not in known:
        close = difflib.get_close_matches(level, known, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else "; `last-record --list-levels` lists the training set"
        raise UnknownLevelError(f"unknown BabyAI level {level!r}{hint}")
    return level


@contextlib.contextmanager
def quiet():
    """Swallow minigrid's stdout prints ("Sampling rejected", mission-generation timeouts)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def make_env(level: str, max_steps: int | None = None):
    """A gymnasium BabyAI env. `max_steps` overrides the level's own limit."""
    import gymnasium as gym

    check_level(level)
    kwargs = {} if not max_steps else {"max_steps": int(max_steps)}
    with quiet():
        return gym.make(level, **kwargs)


@dataclass
class Step:
    """One observation of an episode, as the observation message carries it."""

    step: int
    image: np.ndarray  # IMAGE_SHAPE, uint8
    direction: int
    mission: str
    reward: float = 0.0
    terminated: bool = False
    truncated: bool = False

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


class Episode:
    """Drives one env through episodes: reset with a seed, step with actions."""

    def __init__(self, level: str, max_steps: int | None = None):
        self.level = level
        self.env = make_env(level, max_steps)
        self.seed: int | None = None
        self.last: Step | None = None

    def reset(self, seed: int) -> Step:
        self.seed = int(seed)
        with quiet():
            obs, _ = self.env.reset(seed=self.seed)
        self.last = Step(0, obs["image"].astype(np.uint8), int(obs["direction"]), obs["mission"])
        return self.last

    def step(self, action: int) -> Step:
        if not 0 <= action < NUM_ACTIONS:
            raise ValueError(f"action {action} outside 0..{NUM_ACTIONS - 1}")
        obs, reward, terminated, truncated, _ = self.env.step(int(action))
        self.last = Step(
            self.last.step + 1,
            obs["image"].astype(np.uint8),
            int(obs["direction"]),
            obs["mission"],
            float(reward),
            bool(terminated),
            bool(truncated),
        )
        return self.last

    def close(self) -> None:
        self.env.close()
