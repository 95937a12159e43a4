"""The plan of an experiment: every run, evaluation and RL job, where each goes and the command that makes
it, from the settings alone (pure: it runs nothing and writes nothing, so it is tested without processes).

Each stage's folder is named by a hash of the settings it depends on, so a changed setting changes only
the folders of what it affects, and everything else is reused.
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from ..envs.levels import TRAIN_LEVELS
from ..evaluate.config import EvalConfig
from ..evaluate.report import read_jsonl
from ..models import methods as methods_
from ..options import RunFlags, to_argv
from ..rl.config import RLConfig
from ..tvi.config import TrainConfig
from .config import DEFAULT_LAMBDA, DEFAULT_VARIANT, MODEL_STUDIES, ExperimentConfig, parse_study

LATER_SETTINGS = {"tau_final": 0.0}  # last-train settings added after the first cached runs, at their defaults
CHUNK = 12  # training levels recorded per bag folder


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
                        # validation is read for its table alone: no pictures (a second of CPU each, many jobs)
                        **({"levels": cfg.val_levels, "episodes": cfg.val_episodes, "max_steps": cfg.val_max_steps,
                            "pictures": False}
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
