"""The settings of a zero-shot evaluation: last-eval's options, and what the experiment's plan runs it with."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..envs.levels import EVAL_LEVELS
from ..options import option


@dataclass
class EvalConfig:
    levels: list[str] = option(list(EVAL_LEVELS), "BabyAI ids (default: Table 1's)")
    episodes: int = option(100, "episodes per level")
    first_episode: int = option(0, "the first episode of each level's seed block (0: the episodes every table "
                                   "uses; a later one gives unused episodes, for a second look at a choice)")
    in_process: bool = option(False, "batched in this process instead of through the nodes")
    workers: int = option(1, "node triplets side by side (graph mode)")
    batch: int = option(32, "environments stepped at once (in-process)")
    max_steps: int = option(0, "step limit per episode (0: each level's own)")
    sample: bool = option(False, "sample skills and actions instead of the most likely")
    window: int = option(0, "causal attention span in steps (0: the checkpoint's)")
    device: str = option("cpu", "torch device: cpu, cuda, cuda:1, ...")
    threads: int = option(1, "torch threads in-process (1: a step of a small net gains nothing from more)")
    action_timeout: float = option(30.0, "graph mode: an episode whose action takes longer ends truncated "
                                         "(seconds)")
    skills: list[str] = option(["p"], "in-process: skill probes, each a row of the table: p (p's own choice), "
                                      "fixed (each kept skill in turn, held for the whole episode), random (a "
                                      "uniformly random kept skill at p's boundaries), shuffled (p's choice "
                                      "through a permutation of the kept skills drawn per episode)")
    labels: list[str] = option([], "names of the checkpoints in the tables (none: their methods)")
    namespace: str = option("", "graph mode: the teams' namespace, <namespace>/w<i>, for a viewer or a Foxglove "
                                "layout (empty: a new /e<id> per run; run ids keep runs apart either way)")
    render: bool = option(False, "graph mode: the bridges publish each step's frame on <namespace>/w<i>/image")
    videos: int = option(0, "videos of this many episodes per level and checkpoint into --out/videos: the "
                            "lowest seeds, successes and failures as they come (never chosen by outcome)")
    out: Path = option(Path("runs/eval"), "folder for the results (new or empty)")
