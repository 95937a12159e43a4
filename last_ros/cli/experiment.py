"""last-experiment: the paper's Table 1 experiment, from nothing to docs/RESULTS.md.

    last-experiment                                  # the default size, on this machine (hours)
    last-experiment --size paper --device cuda       # the paper's model size on a GPU
    last-experiment --quick --root /tmp/x --results /tmp/x/RESULTS.md   # a smoke run (minutes)
    last-experiment ... --status                     # where a run stands: done, running, to do

Stages, each cached under --root (a folder named by a hash of the settings
it depends on), so the run resumes where it stopped and a changed setting
reruns only what it affects:

1. record    the training set through env_bridge + recorder (last-record), a
             chunk of levels at a time
2. segment   the initial segmentation (rules; the bot's subgoals too for
             last-expert-subgoals)
3. train     every method (LAST and BC with --seeds training seeds, the rest
             --other-seeds), LAST at each lambda of the study and with each
             --compressions term, keeping the --snapshots epochs; --jobs at once
4. validate  every snapshot on the validation levels (training levels,
             held-out evaluation seeds): each method's training length and
             LAST's compression term and lambda are chosen here, never on the
             evaluation levels
5. evaluate  the chosen snapshots zero-shot on the five evaluation levels
6. rl        with --rl-tasks: online RL of LAST's and the baselines' chosen
             checkpoints on downstream tasks, --rl-seeds each (last-rl)
7. report    RESULTS.md: Table 1 with intervals over seeds and episodes, the
             paired difference LAST - BC, the ablations, the validation
             choices, the lambda study, the skill libraries, the command,
             commit and wall time; the RL curves; pictures beside it
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

from ..options import add_dataclass_options, dataclass_from_args, option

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
# What might make TVI merge pieces and share skills (issue 8): a shorter warm-up before the compression
# term acts, the Gumbel temperature annealed 1 -> 0.1, and q's beta logits scaled down (q(beta) stays soft,
# so App. E's entropy is not 0), each on its own on top of the default variant.
STUDIES = ["warmup=0.1", "tau_final=0.1", "beta_logit_scale=0.1"]
MODEL_STUDIES = {"beta_logit_scale": "--beta-logit-scale", "pi_history": "--pi-history"}  # ModelConfig settings last-train has a flag for


@dataclass
class ExperimentConfig:
    root: str = option("runs/experiment", "folder for every stage's output (reused: the run resumes)")
    results: str = option("docs/RESULTS.md", "the report; its pictures go to results/ beside it")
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
    rl_tasks: list[str] = option([], "online RL on these downstream tasks (step 4), after Table 1: e.g. "
                                     "BabyAI-SynthLoc-v0 (none by default: hours per task)")
    rl_methods: list[str] = option(["last", "bc", "flat", "last-no-mdl", "love", "lisa"],
                                   "RL methods: a trained method's chosen checkpoint fine-tuned (bc: over actions), "
                                   "or flat SAC from scratch")
    rl_seeds: int = option(3, "RL seeds per method and task")
    rl_steps: int = option(20_000, "RL budget in environment steps")
    rl_eval_every: int = option(2_000, "RL: environment steps between held-out evaluations")
    rl_eval_episodes: int = option(32, "RL: held-out evaluation episodes")
    quick: bool = option(False, "a smoke run: 3 levels x 6 demonstrations, 2 epochs, tiny evaluations")
    status: bool = option(False, "print what is done, running (in another last-experiment) and still to do, "
                                 "stage by stage, and exit: runs nothing")


def quick(cfg: ExperimentConfig) -> ExperimentConfig:
    """--quick: the whole pipeline in minutes, for checking it works, not for numbers. Settings given
    explicitly (not at their defaults) are kept."""
    levels = cfg.levels or ["BabyAI-GoToLocal-v0", "BabyAI-PickupLoc-v0", "BabyAI-PutNextLocal-v0"]
    small = {"levels": levels, "demos_per_level": 6, "epochs": 2, "snapshots": [1, 2], "seeds": 2, "studies": [],
             "val_levels": levels[:2], "val_episodes": 3, "val_max_steps": 32, "eval_episodes": 3,
             "rl_seeds": 2, "rl_steps": 120, "rl_eval_every": 60, "rl_eval_episodes": 3}
    default = ExperimentConfig()
    for name, value in small.items():
        if getattr(cfg, name) == getattr(default, name):
            setattr(cfg, name, value)
    return cfg


LATER_SETTINGS = {"tau_final": 0.0}  # last-train settings added after the first cached runs, at their defaults


def parse_study(text: str) -> tuple[str, object]:
    """"warmup=0.1" -> ("warmup", 0.1): a last-train setting (or a ModelConfig one it has a flag for) and
    its value, of the setting's own type. ValueError naming the study otherwise."""
    from ..models.transformers import ModelConfig
    from ..tvi.train import TrainConfig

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


def say(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)


def try_lock(path: Path):
    """The open file `path` holding an exclusive flock, or None if another process holds it."""
    f = open(path, "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


class Jobs:
    """Up to `n` subprocesses at once, each with cores / n threads; the output of each goes to its log.

    Each job holds a lock beside its log (an flock the subprocess inherits, so it is held until the job
    ends even if this process is killed). A second last-experiment on the same root therefore never runs
    a job twice or deletes one in progress: it waits for the holder, then runs the job itself only if
    it is still unfinished.
    """

    def __init__(self, n: int, tick=None):
        self.n = max(1, n)
        self.tick, self.ticked = tick, time.monotonic()  # tick(): called about once a minute while waiting
        self.threads = str(max(1, (os.cpu_count() or 2) // self.n))
        self.running: list[tuple] = []
        self.waiting: list[tuple] = []
        self.failed: list[str] = []

    def run(self, name: str, argv: list[str], log: Path, done=None, finished=None, prepare=None) -> None:
        """Run `argv` as job `name` unless `finished()` says it is done; `prepare()` runs first, under the
        job's lock (clearing what an interrupted run left); `done(seconds)` after it succeeds."""
        while len(self.running) >= self.n:
            self._reap()
        log.parent.mkdir(parents=True, exist_ok=True)
        job = (name, argv, log, done, finished or (lambda: False), prepare)
        lock = self._lock(log)
        if lock is None:
            say(f"wait  {name}: another last-experiment on this root is running it")
            self.waiting.append(job)
        else:
            self._start(job, lock)

    @staticmethod
    def _lock(log: Path):
        return try_lock(log.with_name(log.name + ".lock"))

    def _start(self, job: tuple, lock) -> None:
        name, argv, log, done, finished, prepare = job
        if finished():  # done by another process since it was asked for
            lock.close()
            say(f"done  {name} (by another last-experiment)")
            return
        if prepare is not None:
            prepare()
        env = {**os.environ, "OMP_NUM_THREADS": self.threads, "MKL_NUM_THREADS": self.threads}
        say(f"start {name}")
        out = open(log, "a")  # appended: what an earlier sitting's run of the job printed is kept
        out.write(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} last-experiment: {name}\n")
        out.flush()
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env, pass_fds=(lock.fileno(),))
        out.close()  # the child has its own
        self.running.append((name, proc, time.perf_counter(), log, done, lock))

    def _reap(self, block: bool = True) -> None:
        """Wait until a running job ends or a waited-for one is free (not at all with block=False)."""
        while True:
            for job in list(self.waiting):
                if len(self.running) >= self.n:
                    break
                lock = self._lock(job[2])
                if lock is not None:
                    self.waiting.remove(job)
                    self._start(job, lock)
                    return
            for item in list(self.running):
                name, proc, t0, log, done, lock = item
                if proc.poll() is not None:
                    self.running.remove(item)
                    dt = time.perf_counter() - t0
                    if proc.returncode:
                        self.failed.append(name)
                        tail = log.read_text().strip().splitlines()[-3:]
                        say(f"FAILED {name} (status {proc.returncode}, {dt:.0f} s): " + " | ".join(tail) + f"; log {log}")
                    else:
                        say(f"done  {name} ({dt:.0f} s)")
                        if done is not None:
                            done(dt)
                    lock.close()  # after `done`: whoever takes the lock next sees the job finished
                    return
            if not block:
                return
            if self.tick is not None and time.monotonic() - self.ticked > 60:
                self.tick()
                self.ticked = time.monotonic()
            time.sleep(0.5)

    def wait(self) -> None:
        while self.running or self.waiting:
            self._reap()
        if self.failed:
            raise RuntimeError(f"{len(self.failed)} job(s) failed: {', '.join(self.failed)}")


class Experiment:
    def __init__(self, cfg: ExperimentConfig, argv: list[str]):
        from ..envs.levels import TRAIN_LEVELS

        self.cfg, self.argv = cfg, argv
        self.root = Path(cfg.root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.levels = list(cfg.levels or TRAIN_LEVELS)
        self.timings_file = self.root / "timings.json"
        self.timings = json.loads(self.timings_file.read_text()) if self.timings_file.exists() else {}
        rec = {"levels": self.levels, "episodes": cfg.demos_per_level}
        self.demos = self.root / f"demos-{digest(rec)}"
        self.data_id = digest(rec)
        self.jobs = Jobs(cfg.jobs, tick=self.timed)
        self.py = sys.executable
        self.started = round(time.time())
        self.sitting_id = f"{self.started}-{os.getpid()}"

    def stage(self, text: str) -> None:
        self.timed()
        say(text)

    def timed(self, key: str = "", seconds: float = 0.0) -> None:
        """Add `seconds` to stage `key`'s job time, and bring this sitting's interval in timings["sittings"]
        up to now (the report's wall time is the union of the sittings', so that two at once count once,
        and a sitting killed later keeps what it had done)."""
        with self.exclusive("timings", quiet=True):  # another last-experiment on this root may add its own
            self.timings = json.loads(self.timings_file.read_text()) if self.timings_file.exists() else {}
            if key:
                self.timings[key] = round(self.timings.get(key, 0) + seconds, 1)
            self.timings.setdefault("sittings", {})[self.sitting_id] = [self.started, round(time.time())]
            self.timings_file.write_text(json.dumps(self.timings, indent=1))

    @contextmanager
    def exclusive(self, what: str, quiet: bool = False):
        """Hold the root's lock `what` (waiting for another last-experiment that holds it)."""
        path = self.root / f".{what}.lock"
        f = try_lock(path)
        if f is None:
            if not quiet:
                say(f"waiting for another last-experiment on {self.root} to finish its {what}")
            f = open(path, "w")
            fcntl.flock(f, fcntl.LOCK_EX)
        with f:
            yield

    # -- 1. record ---------------------------------------------------------------------------------------
    def record(self) -> None:
        from ..envs.levels import TRAIN_SEED_START
        from .record import record

        chunks = [self.levels[i:i + 12] for i in range(0, len(self.levels), 12)]
        for i, chunk in enumerate(chunks):
            part = self.demos / f"part{i}"
            if (part / "DONE").exists():
                continue
            if part.exists():  # an interrupted chunk: set aside (never deleted), record it again
                aside = part.with_name(f"{part.name}.interrupted-{time.strftime('%Y%m%d-%H%M%S')}")
                part.rename(aside)
                say(f"{part} was interrupted: kept as {aside}, recording it again")
            say(f"record {len(chunk)} levels x {self.cfg.demos_per_level} into {part} ({i + 1}/{len(chunks)})")
            t0 = time.perf_counter()
            if record(chunk, self.cfg.demos_per_level, self.cfg.record_workers, part, TRAIN_SEED_START,
                      progress=False):
                raise RuntimeError(f"recording {part} failed; its logs are in {part / 'logs'}")
            (part / "DONE").write_text("")
            self.timed("record", time.perf_counter() - t0)

    def bags(self) -> list[Path]:
        return sorted(p for p in self.demos.glob("part*") if (p / "DONE").exists())

    # -- 2. segment --------------------------------------------------------------------------------------
    def segment(self) -> None:
        from . import segment

        backends = ["rules"] + (["expert"] if "last-expert-subgoals" in self.cfg.methods else [])
        t0 = time.perf_counter()
        for backend in backends:
            if segment.main([*map(str, self.bags()), "--backend", backend, "--no-progress"]):
                raise RuntimeError(f"segmenting {self.demos} ({backend}) failed")
        self.timed("segment", time.perf_counter() - t0)

    # -- 3. train ----------------------------------------------------------------------------------------
    def runs(self, chosen: tuple | None = None) -> list[dict]:
        """Every training run: {method, seed, lam, variant, name, folder, settings}. LAST has a variant
        (compression term, lambda, study) per pair of --compressions and --lambdas and per --studies
        setting, seed 0 each; the variant chosen on validation (App. E at lambda 0.1 until then) gets
        every seed."""
        from ..evaluate.experiment_report import variant_order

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
                    out.append(self.run(method, seed, variant) | {"study": method == "last" and variant != chosen})
        return out

    def run(self, method: str, seed: int, variant: tuple) -> dict:
        from ..tvi import methods as methods_
        from ..tvi.train import TrainConfig

        comp, lam, study = variant
        override = "" if comp in ("", "mdl") else comp  # App. E's is LAST's own term: no override
        tc = TrainConfig(method=method, size=self.cfg.size, epochs=self.cfg.epochs, lam=lam, seed=seed,
                         snapshots=self.cfg.snapshots, compression=override)
        flags = []
        if study:
            key, value = parse_study(study)
            if key in MODEL_STUDIES:
                tc.model, flags = {key: value}, [MODEL_STUDIES[key], str(value)]
            else:
                setattr(tc, key, value)
                flags = ["--" + key.replace("_", "-"), str(value)]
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
        return {"method": method, "seed": seed, "lam": lam, "variant": variant, "name": name, "folder": folder,
                "settings": settings, "flags": flags}

    def train(self, runs: list[dict]) -> None:
        for r in runs:
            if (r["folder"] / "DONE").exists():
                continue
            s = r["settings"]
            argv = [self.py, "-m", "last_ros.cli.train", *map(str, self.bags()), "--method", r["method"],
                    "--out", str(r["folder"]), "--size", s["size"], "--epochs", str(s["epochs"]), "--lambda",
                    str(s["lam"]), "--seed", str(s["seed"]), "--snapshots", ",".join(map(str, s["snapshots"])),
                    "--device", self.cfg.device, "--no-progress"]
            if s["compression"]:
                argv += ["--compression", s["compression"]]
            argv += r["flags"]
            self.jobs.run(f"train {r['name']}", argv, r["folder"] / "train.log",
                          done=lambda dt, r=r: ((r["folder"] / "DONE").write_text(f"{dt:.0f}\n"),
                                                self.timed("train", dt)),
                          finished=(r["folder"] / "DONE").exists)
        self.jobs.wait()

    # -- 4. validate, 5. evaluate --------------------------------------------------------------------------
    def evaluation(self, kind: str, run: dict, epochs: list[int]) -> Path:
        """The folder of `run`'s evaluation (kind "val" or "eval") of the snapshots `epochs`."""
        cfg = self.cfg
        settings = ({"levels": cfg.val_levels, "episodes": cfg.val_episodes, "max_steps": cfg.val_max_steps}
                    if kind == "val" else {"levels": "eval", "episodes": cfg.eval_episodes})
        return self.root / f"{kind}-{digest(settings)}" / (run["folder"].name + "-e" + "_".join(map(str, epochs)))

    @staticmethod
    def log_of(out: Path) -> Path:
        """An evaluation's log, beside its folder (not with_suffix: "last-lam0.1-s0-..." would be
        "last-lam0.log", one log for every seed)."""
        return out.with_name(out.name + ".log")

    def chosen(self, runs: list[dict], choice: dict) -> list[tuple[dict, list[int]]]:
        """Each run with its snapshot chosen on validation: what stage 5 evaluates."""
        return [(r, [choice["best"][(r["method"], r["variant"])][0]]) for r in runs]

    def evaluate(self, kind: str, todo: list[tuple[dict, list[int]]]) -> None:
        cfg = self.cfg
        for run, epochs in todo:
            out = self.evaluation(kind, run, epochs)
            if (out / "episodes.jsonl").exists():
                continue
            ckpts = [str(run["folder"] / f"checkpoint_e{e}.pt") for e in epochs]
            argv = [self.py, "-m", "last_ros.cli.eval", *ckpts, "--in-process", "--out", str(out), "--no-progress",
                    "--labels", ",".join(f"e{e}" for e in epochs), "--device", cfg.device]
            if kind == "val":
                argv += ["--levels", ",".join(cfg.val_levels), "--episodes", str(cfg.val_episodes),
                         "--max-steps", str(cfg.val_max_steps)]
            else:
                argv += ["--episodes", str(cfg.eval_episodes)]
            self.jobs.run(f"{kind} {run['name']} (epochs {', '.join(map(str, epochs))})", argv,
                          self.log_of(out), done=lambda dt, kind=kind: self.timed(kind, dt),
                          finished=(out / "episodes.jsonl").exists,
                          # an interrupted evaluation: derived data, made again (under the job's lock)
                          prepare=lambda out=out: out.exists() and shutil.rmtree(out))
        self.jobs.wait()

    def choose(self, runs: list[dict]) -> dict:
        """Validation success of every snapshot; the best epoch of each method (LAST: of each variant), and
        LAST's variant: the one whose seed-0 run scored best at its best epoch (ties: App. E at 0.1)."""
        from ..evaluate.report import read_jsonl

        score = {}
        for r in runs:
            rows = read_jsonl(self.evaluation("val", r, self.cfg.snapshots) / "episodes.jsonl")
            for e in self.cfg.snapshots:
                mine = [x for x in rows if x.method == f"e{e}"]
                score[(r["name"], e)] = sum(x.success for x in mine) / max(len(mine), 1)
        groups = {}
        for r in runs:
            groups.setdefault((r["method"], r["variant"]), []).append(r)
        best = {}
        for key, members in groups.items():
            mean = {e: sum(score[(m["name"], e)] for m in members) / len(members) for e in self.cfg.snapshots}
            best[key] = (max(self.cfg.snapshots, key=lambda e: (mean[e], -e)), mean)  # ties: the shorter
        seed0 = {r["variant"]: max(score[(r["name"], e)] for e in self.cfg.snapshots)
                 for r in runs if r["method"] == "last" and r["seed"] == 0}
        variant = max(seed0, key=lambda v: (seed0[v], v == DEFAULT_VARIANT)) if seed0 else DEFAULT_VARIANT
        return {"score": score, "best": best, "variant": variant}

    # -- 6. online RL -------------------------------------------------------------------------------------
    def rl_runs(self, runs: list[dict], choice: dict) -> list[dict]:
        """{task, method, seed, checkpoint, rl_method, folder} for each RL run: a method's seed-0 checkpoint
        at its chosen length (flat SAC takes BC's only for its shape and goal table)."""
        cfg = self.cfg
        start = {}
        for r in runs:
            if r["seed"] == 0 and (r["method"] != "last" or r["variant"] == choice["variant"]):
                start[r["method"]] = r["folder"] / f"checkpoint_e{choice['best'][(r['method'], r['variant'])][0]}.pt"
        settings = {"steps": cfg.rl_steps, "eval_every": cfg.rl_eval_every, "eval_episodes": cfg.rl_eval_episodes}
        out = []
        for task in cfg.rl_tasks:
            for m in cfg.rl_methods:
                source = "bc" if m in ("bc", "flat") else m
                if source not in start:
                    continue
                rl_method = m if m in ("bc", "flat") else "hierarchical"
                for seed in range(cfg.rl_seeds):
                    folder = (self.root / f"rl-{digest([settings, str(start[source])])}" / task.removeprefix("BabyAI-")
                              / f"{m}-s{seed}")
                    out.append({"task": task, "method": m, "seed": seed, "checkpoint": start[source],
                                "rl_method": rl_method, "folder": folder})
        return out

    def rl(self, todo: list[dict]) -> None:
        cfg = self.cfg
        for r in todo:
            if (r["folder"] / "DONE").exists():
                continue
            argv = [self.py, "-m", "last_ros.cli.rl", "--checkpoint", str(r["checkpoint"]), "--method", r["rl_method"],
                    "--level", r["task"], "--steps", str(cfg.rl_steps), "--eval-every", str(cfg.rl_eval_every),
                    "--eval-episodes", str(cfg.rl_eval_episodes), "--seed", str(r["seed"]), "--device", cfg.device,
                    "--out", str(r["folder"])]
            self.jobs.run(f"rl {r['task'].removeprefix('BabyAI-')} {r['method']}-s{r['seed']}", argv,
                          r["folder"] / "rl.log", done=lambda dt, r=r: ((r["folder"] / "DONE").write_text(f"{dt:.0f}\n"),
                                                                          self.timed("rl", dt)),
                          finished=(r["folder"] / "DONE").exists)
        self.jobs.wait()

    # -- where it stands ---------------------------------------------------------------------------------
    def status(self) -> int:
        """--status: each stage's jobs, done, running (their lock held by another last-experiment) or to do,
        in the order main() takes them. Runs nothing; what follows validation is listed once it is done."""
        def running(log: Path) -> bool:
            lock = log.with_name(log.name + ".lock")
            if not lock.exists():
                return False
            f = try_lock(lock)
            if f is not None:
                f.close()
            return f is None

        def epoch(r: dict) -> str:
            try:
                rows = (r["folder"] / "metrics.csv").read_text().strip().splitlines()[1:]
            except OSError:
                return ""
            return f"epoch {rows[-1].split(',', 1)[0]} of {r['settings']['epochs']}" if rows else ""

        def show(stage: str, jobs: list[tuple[str, bool, Path, str]]) -> None:
            """jobs: (name, finished, log, progress)."""
            states = [("done" if done else "running" if running(log) else "started" if log.exists() else "to do",
                       name, progress) for name, done, log, progress in jobs]
            counts = {k: sum(st == k for st, *_ in states) for k in ("done", "running", "started", "to do")}
            print(f"{stage:<9} {len(jobs)} jobs: " + ", ".join(f"{n} {k}" for k, n in counts.items() if n))
            for st, name, progress in states:
                if st != "done":
                    print(f"  {st:<8} {name}" + (f" ({progress})" if progress and st != "to do" else ""))

        def trained(rs):
            return [(r["name"], (r["folder"] / "DONE").exists(), r["folder"] / "train.log", epoch(r)) for r in rs]

        def evaluated(pairs):
            return [(r["name"], (out / "episodes.jsonl").exists(), self.log_of(out), "")
                    for r, out in pairs]

        cfg = self.cfg
        print(f"experiment in {self.root}: methods {', '.join(cfg.methods)}")
        chunks = -(-len(self.levels) // 12)
        print(f"record    {len(self.bags())} of {chunks} chunks of training levels recorded")
        runs = self.runs()
        show("train", trained(runs))
        val = [(r, self.evaluation("val", r, cfg.snapshots)) for r in runs]
        show("validate", evaluated(val))
        if not all((out / "episodes.jsonl").exists() for _, out in val):
            print("evaluate  after validation: it chooses each method's training length and LAST's variant")
            print("rl        after validation" if cfg.rl_tasks else "rl        none (no --rl-tasks)")
        else:
            from ..evaluate.experiment_report import variant_text

            choice = self.choose(runs)
            print(f"chosen    LAST with {variant_text(choice['variant'])}")
            if choice["variant"] != DEFAULT_VARIANT:
                runs = self.runs(choice["variant"])  # its seeds, trained and validated after the choice
                seeds = [r for r in runs if r["method"] == "last" and r["variant"] == choice["variant"]]
                show("train", trained(seeds))
                show("validate", evaluated([(r, self.evaluation("val", r, cfg.snapshots)) for r in seeds]))
            show("evaluate", evaluated([(r, self.evaluation("eval", r, e)) for r, e in self.chosen(runs, choice)]))
            rl = self.rl_runs(runs, choice) if cfg.rl_tasks else []
            if rl:
                show("rl", [(f"{r['task'].removeprefix('BabyAI-')} {r['method']}-s{r['seed']}",
                             (r["folder"] / "DONE").exists(), r["folder"] / "rl.log", "") for r in rl])
            else:
                print("rl        none (no --rl-tasks)")
        results = Path(cfg.results)
        written = results.exists() and time.strftime("written %Y-%m-%d %H:%M", time.localtime(results.stat().st_mtime))
        print(f"report    {results}: {written or 'not written yet'}")
        from ..evaluate.experiment_report import wall_time

        if self.timings:
            print(f"time      {wall_time(self.timings) / 60:.0f} min of wall time so far, over "
                  f"{len(self.timings.get('sittings', {}))} sitting(s)")
        return 0

    # -- the whole ---------------------------------------------------------------------------------------
    def main(self) -> int:
        say(f"experiment in {self.root}: {len(self.levels)} training levels x {self.cfg.demos_per_level}, "
            f"methods {', '.join(self.cfg.methods)}, {self.cfg.epochs} epochs (snapshots "
            f"{', '.join(map(str, self.cfg.snapshots))}), size {self.cfg.size}, device {self.cfg.device}")
        with self.exclusive("data"):  # one recorder and segmenter per root
            self.stage("== 1. record"), self.record()
            self.stage("== 2. segment"), self.segment()
        runs = self.runs()
        table1, study = [r for r in runs if not r["study"]], [r for r in runs if r["study"]]
        if study:  # Table 1 with App. E's LAST first: a run stopped during the variant study has its table
            self.stage(f"== 3. train: Table 1's {len(table1)} runs, then the variant study's {len(study)}")
            self.train(table1)
            self.stage("== 4. validate"), self.evaluate("val", [(r, self.cfg.snapshots) for r in table1])
            self.table(table1, self.choose(table1), pending=study)
        self.stage(f"== 3. train: {len(runs)} runs"), self.train(runs)
        self.stage("== 4. validate"), self.evaluate("val", [(r, self.cfg.snapshots) for r in runs])
        choice = self.choose(runs)
        if choice["variant"] != DEFAULT_VARIANT:  # LAST's seeds for the variant chosen
            runs = self.runs(choice["variant"])
            from ..evaluate.experiment_report import variant_text

            say(f"LAST with {variant_text(choice['variant'])} chosen on validation: training its seeds"), self.train(runs)
            self.evaluate("val", [(r, self.cfg.snapshots) for r in runs])
            choice = self.choose(runs)
        self.table(runs, choice, self.rl_runs(runs, choice))
        return 0

    def table(self, runs: list[dict], choice: dict, rl: list[dict] = (), pending: list[dict] = ()) -> None:
        """Evaluate the chosen snapshots, run RL, write the report (`pending`: runs still to come)."""
        self.stage("== 5. evaluate"), self.evaluate("eval", self.chosen(runs, choice))
        if rl:
            self.stage(f"== 6. online RL: {len(rl)} runs"), self.rl(rl)
        self.stage("== 7. report")
        from ..evaluate.experiment_report import write_results

        path = write_results(self, runs, choice, list(rl), list(pending))
        say(f"written {path}" + (f": Table 1 so far, the {len(pending)} runs of LAST's variant study to come"
                                 if pending else ""))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="last-experiment", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    add_dataclass_options(ap, ExperimentConfig)
    return ap, ap.parse_args(argv)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap, args = parse_args(argv)
    cfg = dataclass_from_args(ExperimentConfig, args)
    if cfg.quick:
        cfg = quick(cfg)
    from ..tvi.methods import METHODS

    unknown = [m for m in cfg.methods if m not in METHODS]
    if unknown:
        ap.error(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    for study in cfg.studies:
        try:
            parse_study(study)
        except ValueError as exc:
            ap.error(str(exc))
    if cfg.epochs not in cfg.snapshots:
        cfg.snapshots = sorted(set(cfg.snapshots) | {cfg.epochs})
    if any(e > cfg.epochs or e < 1 for e in cfg.snapshots):
        ap.error(f"--snapshots {cfg.snapshots}: each between 1 and --epochs {cfg.epochs}")
    try:
        exp = Experiment(cfg, argv)
        return exp.status() if cfg.status else exp.main()
    except (RuntimeError, ValueError) as exc:
        print(f"last-experiment: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
