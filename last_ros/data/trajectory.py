"""The one trajectory type that flows from the recorder to the trainer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Provenance:
    """Where a trajectory came from: the bag, the bridge's episode id, level and seed."""

    bag: str
    episode_id: int
    level: str
    seed: int


@dataclass
class Trajectory:
    """One demonstration of T actions.

    `images[t]` and `directions[t]` are the observation o_t the actor saw when
    it chose `actions[t]`; `rewards[t]` came back for it. `final_image` is the
    observation after the last action. `subgoals[t]` is the expert's subgoal
    for `actions[t]` ('' when the actor was not the expert); `skills[t]` and
    `betas[t]` the skill node's k_t and beta_t where one ran. `beta_bar` and `g`
    (Sec. 4.1: a new segment starts at t; the annotation of the segment holding
    a_t) are set by a segmentation.
    """

    goal: str  # G, the mission
    images: np.ndarray  # (T, 7, 7, 3) uint8
    directions: np.ndarray  # (T,) uint8
    actions: np.ndarray  # (T,) int64
    rewards: np.ndarray  # (T,) float32
    subgoals: list[str]
    terminated: bool
    truncated: bool
    provenance: Provenance
    final_image: np.ndarray | None = None
    final_direction: int | None = None
    source: str = ""
    beta_bar: np.ndarray | None = None  # (T,) bool
    g: list[str] | None = field(default=None)
    segmentation: str = ""  # the backend that made beta_bar and g ("rules (fallback)" where the LLM failed)
    skills: np.ndarray | None = None  # (T,) k_t from skill_node, where one drove the episode (-1: not received)
    betas: np.ndarray | None = None  # (T,) bool beta_t from skill_node
    models: tuple[str, ...] = ()  # the checkpoints (file digests) whose answers the episode holds: one, for a run

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def success(self) -> bool:
        """BabyAI pays a positive reward only on success."""
        return bool(self.terminated and len(self.rewards) and self.rewards[-1] > 0)

    @property
    def key(self) -> tuple[str, int]:
        """Unique within a dataset: (bag, episode id)."""
        return (self.provenance.bag, self.provenance.episode_id)
