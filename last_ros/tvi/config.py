"""last-train's settings: TrainConfig, every option of the command and every field a run stores and compares
on resume (tvi/train.py trains from it). Its own module, so that the loss and the measurements can name it
without importing the training loop."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..models.transformers import ModelConfig
from ..options import RunFlags, flag_of, option

MAX_K = 10_000  # skills in the library: more would only allocate (paper: K = 100 at most)


@dataclass
class TrainConfig:
    bags: list[str] = option([], "bag folders, .mcap files or folders of bags", positional=True)
    out: str = option("runs/train", "output folder: checkpoint, metrics.csv, TensorBoard logs, pictures")
    method: str = option("last", "the method (see --list-methods)")
    segmentation: str = option("", "stored initial segmentation to train from (default: the method's, rules or expert)")
    size: str = option("default", "model size: default, or paper (256/512, 3 layers, 8 heads)", choices=("default", "paper"))
    model: dict = option({}, "ModelConfig overrides on top of the size preset", keys=ModelConfig, names={
        "beta_logit_scale": ("multiply q's beta logits (the authors' code: 0.01; keeps q(beta) soft)", None),
        "pi_history": ("what pi attends to: episode (o_:t, the paper) or skill (the steps since its skill began, "
                       "so the skill alone carries intent across a boundary)", ("episode", "skill")),
        "pi_goal": ("whether pi reads the goal G; false: G in p only, so the skill must carry what pi needs of the "
                    "mission (methods with skills)", None)})
    epochs: int = option(20, "passes over the training episodes (paper: 80 or 140); past a finished run, it "
                             "trains on with its warm-up and Gumbel schedules at their final values")
    batch_size: int = option(16, "episodes per batch (paper: 16)")
    lr: float = option(3e-4, "AdamW learning rate (paper: 3e-4)")
    kl_weight: float = option(1e-4, "weight of both KL terms of Eq. 3 (paper: 1e-4)")
    lam: float = option(0.1, "lambda, the weight of the compression term (paper: 1, 0.1, 0.01)",
                        flag="--lambda")
    warmup: float = option(0.25, "fraction of the epochs with lambda = 0 and no compression gradient into q")
    compression: str = option("", "override the method's compression term: mdl (App. E), mdl-prior (code length "
                                "against fitted priors), love", choices=("", "mdl", "mdl-prior", "love"))
    tau: float = option(1.0, "Gumbel-softmax temperature")
    tau_final: float = option(0.0, "anneal the Gumbel temperature geometrically from --tau at the first epoch to "
                                   "this at the last (0: constant)")
    K: int = option(100, "size of the skill library (paper: 100)", flag="--K")
    val_fraction: float = option(0.1, "share of the episodes held out for validation")
    eval_episodes: int = option(64, "validation episodes scored after each epoch")
    prune_threshold: float = option(0.01, "keep the skills that start at least this share of q's segments")
    snapshots: list[int] = option([], "epochs whose pruned model is also kept, as checkpoint_e<N>.pt", item=int)
    seed: int = option(0, "random seed (the train/validation split, initialisation, Gumbel noise)")
    device: str = option("cpu", "cpu, cuda, cuda:1, ...")
    max_episodes: int = option(0, "use only the first N episodes (0: all)")

    def check(self) -> None:
        """ValueError naming the first setting that cannot work (as its command-line flag)."""
        if not self.bags:
            raise ValueError("give at least one bag folder")
        flag = lambda name: flag_of(TrainConfig.__dataclass_fields__[name])  # noqa: E731
        rules = [(n, lambda v: v >= 1, "must be >= 1") for n in ("epochs", "batch_size", "K", "eval_episodes")]
        rules += [(n, lambda v: v >= 0, "must be >= 0") for n in ("max_episodes", "lam", "kl_weight", "tau_final")]
        rules += [(n, lambda v: v > 0, "must be > 0") for n in ("lr", "tau")]
        rules += [(n, lambda v: 0 <= v < 1, "must be in [0, 1)") for n in ("val_fraction", "prune_threshold")]
        rules += [("warmup", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
                  ("snapshots", lambda v: all(1 <= e <= self.epochs for e in v), f"each must be in 1..{self.epochs}")]
        rules += [("K", lambda v: v <= MAX_K, f"must be <= {MAX_K}")]
        finite = [(n, math.isfinite, "must be a finite number")  # first: nan fails every bound, and says less
                  for n in TrainConfig.__dataclass_fields__ if isinstance(getattr(self, n), float)]
        for name, ok, why in finite + rules:
            if not ok(getattr(self, name)):
                raise ValueError(f"{flag(name)} {getattr(self, name)}: {why}")
        for name, value in self.model.items():  # ModelConfig overrides (--beta-logit-scale, ...)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"--{name.replace('_', '-')} {value}: must be a finite number")
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise ValueError(f"--out {self.out}: a file, not a folder")
        from ..models.checkpoint import device_problem
        from ..models.methods import METHODS

        if self.method not in METHODS:
            raise ValueError(f"--method {self.method}: choose from {', '.join(METHODS)}")
        if device_problem(self.device):
            raise ValueError(f"--device {self.device}: {device_problem(self.device)}")


@dataclass
class TrainRunFlags(RunFlags):
    """How a last-train sitting runs: not TrainConfig settings, which a run stores and compares on resume."""
    resume: bool = option(True, "resume from --out's checkpoint (--no-resume: start over even if it holds one)")
