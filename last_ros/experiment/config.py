"""The experiment's settings: ExperimentConfig (last-experiment's options) with check() and resolved(), the
methods and validation levels it chooses among, and --quick's smoke settings; and DemoConfig, last-demo's
(the pipeline on a small default, demo.py)."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

from ..models import methods as methods_
from ..models.transformers import ModelConfig
from ..nodes.config import DEMO_EPISODES, DEMO_LEVELS, DEMO_WORKERS
from ..options import option
from ..tvi.config import TrainConfig

ALL_METHODS = ["last", "last-no-mdl", "bc", "love", "lisa", "last-no-initial-segmentation", "last-no-g",
               "last-no-constraint", "last-expert-subgoals"]
ABLATIONS = ["last-no-initial-segmentation", "last-no-g", "last-no-constraint", "last-expert-subgoals"]
# Training levels of several kinds (navigation, doors, keys, objects, sequences) for choosing settings:
# their evaluation seeds were never recorded, and none is an evaluation level or a variant of one.
VAL_LEVELS = ["BabyAI-GoTo-v0", "BabyAI-Pickup-v0", "BabyAI-PutNextS6N3-v0", "BabyAI-GoToImpUnlock-v0",
              "BabyAI-KeyCorridorS4R3-v0", "BabyAI-OpenDoorsOrderN4-v0", "BabyAI-MoveTwoAcrossS5N2-v0",
              "BabyAI-GoToSeq-v0"]
DEFAULT_LAMBDA = 0.1
DEFAULT_VARIANT = ("mdl", DEFAULT_LAMBDA, "")  # LAST as the paper writes it: App. E's MDL at lambda 0.1
# What might make TVI merge pieces and share skills: a shorter warm-up before the compression term acts,
# the Gumbel temperature annealed 1 -> 0.1, and q's beta logits scaled down (q(beta) stays soft, so
# App. E's entropy is not 0), each on its own on top of the default variant.
STUDIES = ["warmup=0.1", "tau_final=0.1", "beta_logit_scale=0.1"]
MODEL_STUDIES = tuple(TrainConfig.__dataclass_fields__["model"].metadata["names"])  # ModelConfig settings a study may set
QUICK_ROOT = str(Path(tempfile.gettempdir()) / f"last-experiment-quick-{os.getuid()}")  # outside any checkout


@dataclass
class ExperimentConfig:
    root: str = option("runs/experiment", "folder for every stage's output (reused: the run resumes); --quick: "
                                          f"{QUICK_ROOT}")
    results: str = option("", "the report, its pictures in results/ beside it (default: <root>/RESULTS.md; "
                              "the repository's docs/RESULTS.md only when named)")
    levels: list[str] = option([], "training levels (default: the training set of envs/levels.py)")
    demos_per_level: int = option(50, "demonstrations per training level")
    record_workers: int = option(2, "bridge+recorder pairs side by side while recording")
    methods: list[str] = option(ALL_METHODS, "methods to train and evaluate (last-train --list-methods)")
    seeds: int = option(3, "training seeds of LAST and BC")
    other_seeds: int = option(1, "training seeds of every other method")
    epochs: int = option(60, "training epochs of every run")
    snapshots: list[int] = option([20, 40, 60], "epochs kept for choosing the training length", item=int)
    lambdas: list[float] = option([1.0, 0.1, 0.01], "lambda study: LAST trained at each (seed 0)", item=float)
    compressions: list[str] = option(["mdl"], "LAST's compression terms to choose from on validation: mdl (App. E), "
                                              "mdl-prior (code length against fitted priors); each at every lambda")
    studies: list[str] = option(STUDIES, "further LAST variants to choose from on validation, each one last-train "
                                         "setting=value on top of App. E's MDL at lambda 0.1 (seed 0 each)")
    size: str = option("default", "model size: default or paper", choices=("default", "paper"))
    device: str = option("cpu", "training and evaluation device: cpu, cuda, ...")
    jobs: int = option(2, "trainings or evaluations at once (each gets cores / jobs threads)")
    val_levels: list[str] = option(VAL_LEVELS, "validation levels")
    val_episodes: int = option(30, "episodes per validation level")
    val_max_steps: int = option(384, "step limit of a validation episode (the bot needs at most about 330)")
    eval_episodes: int = option(100, "episodes per evaluation level")
    eval_max_steps: int = option(0, "step limit of an evaluation episode (0: each level's own, as Table 1 has it)")
    rl_tasks: list[str] = option([], "online RL on these downstream tasks (step 4), after Table 1: e.g. "
                                     "BabyAI-SynthLoc-v0 (none by default: hours per task)")
    rl_methods: list[str] = option(["last", "bc", "flat", "last-no-mdl", "love", "lisa"],
                                   "RL methods: a trained method's chosen checkpoint fine-tuned (bc: over actions), "
                                   "or flat SAC from scratch")
    rl_seeds: int = option(3, "RL seeds per method and task")
    rl_steps: int = option(20_000, "RL budget in environment steps")
    rl_eval_every: int = option(2_000, "RL: environment steps between held-out evaluations")
    rl_eval_episodes: int = option(32, "RL: held-out evaluation episodes")
    rl_max_steps: int = option(256, "RL: step limit of every episode, training and held-out (the level's own if "
                                    "smaller)")
    quick: bool = option(False, "a smoke run: 3 levels x 6 demonstrations, 2 epochs, tiny evaluations")
    status: bool = option(False, "print what is done, running (in another last-experiment) and still to do, "
                                 "stage by stage, and exit: runs nothing")

    def resolved(self) -> ExperimentConfig:
        """The settings as run: --quick's small ones where not given, and --epochs among the snapshots."""
        cfg = quick(replace(self)) if self.quick else replace(self)
        if cfg.epochs not in cfg.snapshots:
            cfg.snapshots = sorted(set(cfg.snapshots) | {cfg.epochs})
        return cfg

    def check(self) -> None:
        """ValueError naming the first setting that cannot work (of resolved() settings), before anything runs."""
        unknown = [m for m in self.methods if m not in methods_.METHODS]
        if unknown:
            raise ValueError(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(methods_.METHODS)}")
        for study in self.studies:
            parse_study(study)
        if any(e > self.epochs or e < 1 for e in self.snapshots):
            raise ValueError(f"--snapshots {self.snapshots}: each between 1 and --epochs {self.epochs}")


def quick(cfg: ExperimentConfig) -> ExperimentConfig:
    """--quick: the whole pipeline in minutes, for checking it works, not for numbers. Settings given
    explicitly (not at their defaults) are kept."""
    levels = cfg.levels or ["BabyAI-GoToLocal-v0", "BabyAI-PickupLoc-v0", "BabyAI-PutNextLocal-v0"]
    small = {"root": QUICK_ROOT, "levels": levels, "demos_per_level": 6, "epochs": 2, "snapshots": [1, 2], "seeds": 2, "studies": [],
             "val_levels": levels[:2], "val_episodes": 3, "val_max_steps": 32, "eval_episodes": 3,
             "eval_max_steps": 32,  # untrained models would play every episode to each level's full limit
             "rl_seeds": 2, "rl_steps": 120, "rl_eval_every": 120, "rl_eval_episodes": 3, "rl_max_steps": 32}
    default = ExperimentConfig()
    for name, value in small.items():
        if getattr(cfg, name) == getattr(default, name):
            setattr(cfg, name, value)
    return cfg


def results_path(cfg: ExperimentConfig) -> Path:
    """Where the report goes: --results, or RESULTS.md in the root (never a checkout's docs/ by default)."""
    return Path(cfg.results) if cfg.results else Path(cfg.root) / "RESULTS.md"


def parse_study(text: str) -> tuple[str, object]:
    """"warmup=0.1" -> ("warmup", 0.1): a last-train setting (or a ModelConfig one of MODEL_STUDIES) and
    its value, of the setting's own type. ValueError naming the study otherwise."""
    key, sep, raw = text.partition("=")
    fields = {**{f: getattr(TrainConfig(), f) for f in TrainConfig.__dataclass_fields__
                 if f not in ("bags", "out", "device", "method", "seed", "epochs", "snapshots", "lam", "model",
                              "compression", "size")},
              **{f: getattr(ModelConfig(), f) for f in MODEL_STUDIES}}
    if not sep or key not in fields:
        raise ValueError(f"--studies {text!r}: give setting=value, the setting one of {', '.join(sorted(fields))}")
    try:
        return key, type(fields[key])(raw)
    except ValueError:
        raise ValueError(f"--studies {text!r}: {raw!r} is not a {type(fields[key]).__name__}") from None


@dataclass
class DemoConfig:
    out: Path = option(Path("runs/demo"), "folder of every stage's output (reused by the next run)")
    levels: list[str] = option(list(DEMO_LEVELS), "training levels")
    episodes: int = option(DEMO_EPISODES, "demonstrations per level")
    workers: int = option(DEMO_WORKERS, "bridge+recorder pairs side by side")
    epochs: int = option(20, "training epochs")
    lam: float = option(1e-4, "LAST's lambda here: on 60 demonstrations the paper's 0.1, and 0.01, merge every piece "
                              "into one skill; 1e-4 keeps 2-3 (seeds 0-2)", flag="--lambda")
    eval_episodes: int = option(5, "evaluation episodes per level")
    eval_max_steps: int = option(128, "step limit of an evaluation episode (0: each level's own, up to 2,880)")
    pretrained: bool = option(True, "evaluate pretrained/'s LAST and BC beside the demo's own, and film the LAST's "
                                    "first success and first failure")

    def check(self) -> None:
        """ValueError naming a level that is not one, before anything is started or written. (Whether --out
        can be reused is the run's to say: it reads what the folder holds.)"""
        from ..envs.babyai import check_levels

        check_levels(self.levels)

