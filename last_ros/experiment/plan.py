"""The plan of an experiment: every run, evaluation and RL job, where each goes and the command that makes
it, from the settings alone (pure: it runs nothing and writes nothing, so it is tested without processes).

Each stage's folder is named by a hash of the settings it depends on, so a changed setting changes only
the folders of what it affects, and everything else is reused.
"""

from __future__ import annotations

import hashlib
import os
import json
import sys
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from ..envs.levels import TRAIN_LEVELS
from ..evaluate.config import EvalConfig
from ..evaluate.report import read_jsonl
from ..models import methods as methods_
from ..models.transformers import ModelConfig
from ..options import RunFlags, option, to_argv
from ..rl.config import RLConfig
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
LATER_SETTINGS = {"tau_final": 0.0}  # last-train settings added after the first cached runs, at their defaults
CHUNK = 12  # training levels recorded per bag folder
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


def digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:8]


def variant_text(v) -> str:
    """A LAST variant in words: "App. E's MDL at lambda 0.1", "... with warmup=0.1"."""
    names = {"mdl": "App. E's MDL", "mdl-prior": "the code length against fitted priors"}
    return f"{names.get(v[0], v[0])} at lambda {v[1]:g}" + (f" with {v[2]}" if len(v) > 2 and v[2] else "")


def variant_order(v) -> tuple:
    """How LAST's variants are listed: the studies after the plain ones, by term, lambda from large to small."""
    return v[2], v[0], -v[1]


def log_of(out: Path) -> Path:
    """An evaluation's log, beside its folder (not with_suffix: "last-lam0.1-s0-..." would be
    "last-lam0.log", one log for every seed)."""
    return out.with_name(out.name + ".log")


@dataclass(frozen=True)
class TrainRun:
    """One training of the experiment (stage 3): what it trains and where its output goes."""
    method: str
    seed: int
    lam: float
    variant: tuple  # LAST's (compression term, lambda, study); ("", lambda, "") for the other methods
    name: str  # as the logs and --status say it: "last-lam0.1-s0"
    folder: Path
    settings: dict  # the TrainConfig's settings as hashed into the folder's name
    config: TrainConfig
    study: bool = False  # a variant of LAST's study, trained once the Table 1 runs are


@dataclass(frozen=True)
class RLRun:
    """One online RL run (stage 6): a method's chosen checkpoint fine-tuned on a task."""
    task: str
    method: str
    seed: int
    name: str  # "SynthLoc-v0 last-s0"
    folder: Path
    config: RLConfig


class Plan:
    """Every job of an experiment (TrainRun, its evaluations, RLRun) and where its output goes."""

    def __init__(self, cfg: ExperimentConfig):
        self.cfg, self.root = cfg, Path(cfg.root)
        self.levels = list(cfg.levels or TRAIN_LEVELS)
        self.data_id = digest({"levels": self.levels, "episodes": cfg.demos_per_level})
        self.demos = self.root / f"demos-{self.data_id}"
        self.chunks = [self.levels[i:i + CHUNK] for i in range(0, len(self.levels), CHUNK)]

    def bags(self) -> list[Path]:
        """The recorded chunks (each finished, with its DONE mark)."""
        return sorted(p for p in self.demos.glob("part*") if (p / "DONE").exists())

    # -- 3. train ----------------------------------------------------------------------------------------
    def runs(self, chosen: tuple | None = None) -> list[TrainRun]:
        """Every training run. LAST has a variant (compression term, lambda, study) per pair of --compressions
        and --lambdas and per --studies setting, seed 0 each; the variant chosen on validation (App. E at
        lambda 0.1 until then) gets every seed."""
        cfg, out = self.cfg, []
        chosen = chosen or DEFAULT_VARIANT
        for method in cfg.methods:
            n = cfg.seeds if method in ("last", "bc") else cfg.other_seeds
            variants = [("", DEFAULT_LAMBDA, "")]
            if method == "last":
                variants = sorted({(c, lam, "") for c in cfg.compressions for lam in cfg.lambdas}
                                  | {(*DEFAULT_VARIANT[:2], study) for study in cfg.studies} | {chosen},
                                  key=lambda v: (v != chosen, *variant_order(v)))
            for variant in variants:
                for seed in range(n) if method != "last" or variant == chosen else range(1):
                    out.append(self.run(method, seed, variant, study=method == "last" and variant != chosen))
        return out

    def run(self, method: str, seed: int, variant: tuple, study: bool = False) -> TrainRun:
        comp, lam, study = variant
        override = "" if comp in ("", "mdl") else comp  # App. E's is LAST's own term: no override
        tc = TrainConfig(method=method, size=self.cfg.size, epochs=self.cfg.epochs, lam=lam, seed=seed,
                         snapshots=self.cfg.snapshots, compression=override)
        if study:
            key, value = parse_study(study)
            if key in MODEL_STUDIES:
                tc.model = {key: value}
            else:
                setattr(tc, key, value)
        settings = asdict(tc)
        for key in ("bags", "out", "device"):
            settings.pop(key)
        for key, default in LATER_SETTINGS.items():  # added since runs were cached: hashed only when set
            if settings[key] == default:
                settings.pop(key)
        name = (f"{method}" + (f"-{override}" if override else "")
                + (f"-lam{lam:g}" if methods_.get(method).compression or override else "")
                + (f"-{study.replace('=', '').replace('_', '-')}" if study else "") + f"-s{seed}")
        folder = self.root / "train" / f"{name}-{digest([settings, self.data_id])}"
        return TrainRun(method, seed, lam, variant, name, folder, settings, tc, study)

    def train_argv(self, run: TrainRun) -> list[str]:
        """last-train for `run`, on the recorded bags, writing into its folder."""
        tc = replace(run.config, bags=list(map(str, self.bags())), out=str(run.folder), device=self.cfg.device)
        return [sys.executable, "-m", "last_ros.cli.train", *to_argv(tc), *to_argv(RunFlags(progress=False))]

    # -- 4. validate, 5. evaluate --------------------------------------------------------------------------
    def evaluation(self, kind: str, run: TrainRun, epochs: list[int]) -> Path:
        """The folder of `run`'s evaluation (kind "val" or "eval") of the snapshots `epochs`."""
        cfg = self.cfg
        settings = ({"levels": cfg.val_levels, "episodes": cfg.val_episodes, "max_steps": cfg.val_max_steps}
                    if kind == "val" else {"levels": "eval", "episodes": cfg.eval_episodes,
                                           # hashed only when set: the folders of runs from before it existed
                                           **({"max_steps": cfg.eval_max_steps} if cfg.eval_max_steps else {})})
        return self.root / f"{kind}-{digest(settings)}" / (run.folder.name + "-e" + "_".join(map(str, epochs)))

    def eval_argv(self, kind: str, run: TrainRun, epochs: list[int]) -> list[str]:
        """last-eval of `run`'s snapshots `epochs`: on the validation levels (kind "val") or the evaluation ones."""
        cfg = self.cfg
        ec = EvalConfig(checkpoints=[str(run.folder / f"checkpoint_e{e}.pt") for e in epochs], in_process=True,
                        out=self.evaluation(kind, run, epochs), labels=[f"e{e}" for e in epochs], device=cfg.device,
                        **({"levels": cfg.val_levels, "episodes": cfg.val_episodes, "max_steps": cfg.val_max_steps}
                           if kind == "val" else {"episodes": cfg.eval_episodes, "max_steps": cfg.eval_max_steps}))
        return [sys.executable, "-m", "last_ros.cli.eval", *to_argv(ec), *to_argv(RunFlags(progress=False))]

    def chosen(self, runs: list[TrainRun], choice: dict) -> list[tuple[TrainRun, list[int]]]:
        """Each run with its snapshot chosen on validation: what stage 5 evaluates."""
        return [(r, [choice["best"][(r.method, r.variant)][0]]) for r in runs]

    def choose(self, runs: list[TrainRun]) -> dict:
        """Validation success of every snapshot; the best epoch of each method (LAST: of each variant), and
        LAST's variant: the one whose seed-0 run scored best at its best epoch (ties: App. E at 0.1)."""
        score, snapshots = {}, self.cfg.snapshots
        for r in runs:
            rows = read_jsonl(self.evaluation("val", r, snapshots) / "episodes.jsonl")
            for e in snapshots:
                mine = [x for x in rows if x.method == f"e{e}"]
                score[(r.name, e)] = sum(x.success for x in mine) / max(len(mine), 1)
        groups = {}
        for r in runs:
            groups.setdefault((r.method, r.variant), []).append(r)
        best = {}
        for key, members in groups.items():
            mean = {e: sum(score[(m.name, e)] for m in members) / len(members) for e in snapshots}
            best[key] = (max(snapshots, key=lambda e: (mean[e], -e)), mean)  # ties: the shorter
        seed0 = {r.variant: max(score[(r.name, e)] for e in snapshots)
                 for r in runs if r.method == "last" and r.seed == 0}
        variant = max(seed0, key=lambda v: (seed0[v], v == DEFAULT_VARIANT)) if seed0 else DEFAULT_VARIANT
        return {"score": score, "best": best, "variant": variant}

    # -- 6. online RL -------------------------------------------------------------------------------------
    def rl_runs(self, runs: list[TrainRun], choice: dict) -> list[RLRun]:
        """{task, method, seed, config (its RLConfig), folder} for each RL run: a method's seed-0 checkpoint
        at its chosen length (flat SAC takes BC's only for its shape and goal table)."""
        cfg = self.cfg
        start = {}
        for r in runs:
            if r.seed == 0 and (r.method != "last" or r.variant == choice["variant"]):
                start[r.method] = r.folder / f"checkpoint_e{choice['best'][(r.method, r.variant)][0]}.pt"
        settings = {"steps": cfg.rl_steps, "eval_every": cfg.rl_eval_every, "eval_episodes": cfg.rl_eval_episodes}
        if cfg.rl_max_steps != RLConfig.max_steps:  # at the default, the folders of earlier roots stay theirs
            settings["max_steps"] = cfg.rl_max_steps
        out = []
        for task in cfg.rl_tasks:
            for m in cfg.rl_methods:
                source = "bc" if m in ("bc", "flat") else m
                if source not in start:
                    continue
                for seed in range(cfg.rl_seeds):
                    folder = (self.root / f"rl-{digest([settings, str(start[source])])}" / task.removeprefix("BabyAI-")
                              / f"{m}-s{seed}")
                    rc = RLConfig(checkpoint=str(start[source]), method=m if m in ("bc", "flat") else "hierarchical",
                                  level=task, out=str(folder), steps=cfg.rl_steps, eval_every=cfg.rl_eval_every,
                                  eval_episodes=cfg.rl_eval_episodes, max_steps=cfg.rl_max_steps, seed=seed,
                                  device=cfg.device)
                    out.append(RLRun(task, m, seed, f"{task.removeprefix('BabyAI-')} {m}-s{seed}", folder, rc))
        return out

    @staticmethod
    def rl_argv(run: RLRun) -> list[str]:
        return [sys.executable, "-m", "last_ros.cli.rl", *to_argv(run.config)]
