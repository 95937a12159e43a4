"""last-record's settings: RecordConfig, with the check that runs before any node starts, and what a
recording stores of them (record.json) so that a later sitting resumes it (recording.py records)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..envs.expert import PLANNING_BUDGET
from ..envs.levels import EVAL_LEVELS, EXCLUDED_LEVELS, TRAIN_LEVELS, TRAIN_SEED_START, check_train_seed
from ..options import option

DEMO_LEVELS = ("BabyAI-GoToLocal-v0", "BabyAI-PickupLoc-v0", "BabyAI-PutNextLocal-v0")
DEMO_EPISODES, DEMO_WORKERS = 20, 1  # last-demo's recording, which last-record --demo makes


@dataclass
class RecordConfig:
    levels: list[str] = option([], "BabyAI ids; none: the training set (--list-levels)")
    episodes: int = option(50, "demonstrations per level")
    workers: int = option(1, "bridge+recorder pairs side by side")
    out: str = option("data/demos", "folder for the bags (one per worker)")
    seed_start: int = option(TRAIN_SEED_START, "first seed (lower seeds are for evaluation)")
    expert_budget: int = option(PLANNING_BUDGET, "grid cells the bot's searches may expand per episode, its own "
                                                 "work and not seconds, so a seed is skipped on every machine or "
                                                 "on none")

    def levels_to_record(self) -> list[str]:
        """--levels; none on a folder that holds a recording: its own levels (a top-up of --episodes alone);
        none otherwise: the training set."""
        from ..envs.babyai import check_levels

        stored = Path(self.out) / SETTINGS
        return check_levels(self.levels or (read_settings(stored)["levels"] if stored.is_file() else [])) \
            or list(TRAIN_LEVELS)

    def held_out(self) -> list[str]:
        """The levels asked for that are held out for zero-shot evaluation (or variants of one)."""
        return [lv for lv in self.levels_to_record()
                if lv in EVAL_LEVELS or EXCLUDED_LEVELS.get(lv) == "variant of an evaluation level"]

    def check(self) -> None:
        """ValueError (UnknownLevelError for a level) naming the first setting that cannot work, before any node
        starts. Only the logs of a run that recorded nothing may be in --out already (they are appended to), or
        an earlier sitting of this same command (its record.json), which a run resumes or tops up."""
        self.levels_to_record()
        check_train_seed(self.seed_start)
        if self.episodes < 1 or self.workers < 1:
            raise ValueError("--episodes and --workers must be >= 1")
        if self.expert_budget < 1:
            raise ValueError(f"--expert-budget {self.expert_budget}: must be >= 1 cell")
        out = Path(self.out)
        if out.exists() and (not out.is_dir() or any(p.name not in ("logs", SETTINGS, ".lock") for p in out.iterdir())) \
                and not (out / SETTINGS).is_file():
            raise ValueError(f"--out {out} exists and is not empty, and holds no {SETTINGS} to resume from; recorded "
                             "data is never overwritten")


SETTINGS = "record.json"  # what a recording was asked for: a later sitting of the same command resumes it


def read_settings(path: Path) -> dict:
    """What a recording's record.json asked for; ValueError naming the file if it is not one."""
    try:
        there = json.loads(path.read_text())
        if not isinstance(there["levels"], list) or not isinstance(there["episodes"], int):
            raise TypeError("levels or episodes")
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a record.json of last-record ({exc!r})") from None
    return there
