"""BabyAI environments through gymnasium and minigrid: factory, vocabulary, steps.

ROS-free. One `Step` type carries what an observation message carries, so the
bridge node and in-process code produce the same thing from the same env.
"""

from __future__ import annotations

import contextlib
import difflib
import io
import types
from dataclasses import dataclass

import numpy as np

from ..contract import ACTION_NAMES, IMAGE_SHAPE, NUM_ACTIONS, VIEW  # noqa: F401  (envs' vocabulary)

# the words an annotator sees for each action (paper App. B writes actions in words)
ACTION_WORDS = ("turn left", "turn right", "move forward", "pick up", "drop", "toggle", "done")
DONE = ACTION_NAMES.index("done")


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


def check_levels(levels, flag: str = "--levels") -> list[str]:
    """The levels of a list (blanks dropped), each a registered BabyAI id and each once: UnknownLevelError or
    ValueError naming the flag. A level given twice would have its episodes recorded or counted twice."""
    levels = [lv.strip() for lv in levels if lv.strip()]
    for lv in levels:
        check_level(lv)
    twice = sorted({lv for lv in levels if levels.count(lv) > 1})
    if twice:
        raise ValueError(f"{flag}: {', '.join(twice)} given more than once; give each level once")
    return levels


@contextlib.contextmanager
def quiet():
    """Swallow minigrid's stdout prints ("Sampling rejected", mission-generation timeouts)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def make_env(level: str, max_steps: int | None = None):
    """A gymnasium BabyAI env. `max_steps` overrides the level's own limit. Its observations come from
    `agent_view`, equal to minigrid's own and about 2.6 times faster to make."""
    import gymnasium as gym

    check_level(level)
    kwargs = {} if not max_steps else {"max_steps": int(max_steps)}
    with quiet():
        env = gym.make(level, **kwargs)
    env.unwrapped.gen_obs = types.MethodType(_gen_obs, env.unwrapped)
    return env


def _gen_obs(env) -> dict:
    """minigrid's MiniGridEnv.gen_obs, with the image from agent_view."""
    return {"image": agent_view(env), "direction": env.agent_dir, "mission": env.mission}


_OUTSIDE = object()  # a view cell beyond the grid's edge: minigrid's slice fills it with a grey wall


def agent_view(env) -> np.ndarray:
    """The agent's partial view (VIEW, VIEW, 3) uint8, exactly as minigrid's gen_obs()["image"] encodes it.

    minigrid builds it by slicing the grid into a new Grid, rotating that cell by cell once per
    direction step (up to four new Grids), masking what walls hide and encoding what is left: about
    0.3 ms of a 0.55 ms environment step (0.12 ms here), more than the policy's own step in a batch. The
    same cells are read here straight from world coordinates (view_cells); the carried object's cell is
    minigrid's (gen_obs_grid). tests/test_levels.py compares the two at every step of random episodes."""
    from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX

    view, seen, _ = view_cells(env)
    size, half = env.agent_view_size, env.agent_view_size // 2
    view[half][size - 1] = env.carrying  # the agent sees what it carries where it stands
    empty, outside = (OBJECT_TO_IDX["empty"], 0, 0), (OBJECT_TO_IDX["wall"], COLOR_TO_IDX["grey"], 0)
    codes = [(empty if c is None else outside if c is _OUTSIDE else c.encode()) if s else (0, 0, 0)
             for col, vis in zip(view, seen) for c, s in zip(col, vis)]
    return np.array(codes, dtype=np.uint8).reshape(size, size, 3)


def view_cells(env) -> tuple[list, list, tuple]:
    """The agent's view as minigrid's gen_obs_grid sees it, before the carried object is placed:
    (view, seen, (top, right, forward)). view[i][j] is the grid cell at view cell (i, j), i across and j
    away from the agent (which stands at (VIEW // 2, VIEW - 1) facing j = 0), or _OUTSIDE past the grid's
    edge; seen[i][j] is minigrid's visibility mask (Grid.process_vis). View cell (i, j) lies at world
    top + i * right - j * forward, with minigrid's top-left corner."""
    from minigrid.core.constants import DIR_TO_VEC

    size, half = env.agent_view_size, env.agent_view_size // 2
    ax, ay = int(env.agent_pos[0]), int(env.agent_pos[1])
    dx, dy = (int(v) for v in DIR_TO_VEC[env.agent_dir])
    rx, ry = -dy, dx  # minigrid's right_vec
    tx, ty = ax + dx * (size - 1) - rx * half, ay + dy * (size - 1) - ry * half
    width, height, cells = env.grid.width, env.grid.height, env.grid.grid
    view = [[cells[y * width + x] if 0 <= x < width and 0 <= y < height else _OUTSIDE
             for x, y in ((tx + rx * i - dx * j, ty + ry * i - dy * j) for j in range(size))]
            for i in range(size)]  # view[i][j]
    if env.see_through_walls:
        seen = [[True] * size for _ in range(size)]
    else:
        seen = [[False] * size for _ in range(size)]
        seen[half][size - 1] = True
        opaque = [[c is _OUTSIDE or (c is not None and not c.see_behind()) for c in col] for col in view]
        for j in range(size - 1, -1, -1):
            for i in range(size - 1):
                if seen[i][j] and not opaque[i][j]:
                    seen[i + 1][j] = True
                    if j > 0:
                        seen[i + 1][j - 1] = seen[i][j - 1] = True
            for i in range(size - 1, 0, -1):
                if seen[i][j] and not opaque[i][j]:
                    seen[i - 1][j] = True
                    if j > 0:
                        seen[i - 1][j - 1] = seen[i][j - 1] = True
    return view, seen, ((tx, ty), (rx, ry), (dx, dy))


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

    def frame(self, tile_size: int = 16) -> np.ndarray:
        """The current state as minigrid renders it, (H, W, 3) uint8 RGB: the whole grid, the agent's view
        highlighted (the image topic's frame, and a video's)."""
        return self.env.unwrapped.get_frame(highlight=True, tile_size=tile_size)

    def close(self) -> None:
        self.env.close()
