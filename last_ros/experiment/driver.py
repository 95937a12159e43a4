"""The experiment's stages over its plan's jobs, in order (last-experiment after parsing): record, segment,
train, validate, evaluate, RL and the report, each cached under the root so a later sitting resumes, with
the time each took kept in timings.json. Jobs run as processes of their own (jobs.Jobs), the commands of
their configs (plan.Plan)."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

from ..outputs import try_lock
from .jobs import Jobs, say
from .config import DEFAULT_VARIANT, ExperimentConfig, results_path
from .plan import Plan, RLRun, TrainRun, log_of, variant_text


class Experiment:
    """The stages, run in order over the plan's jobs, with the time each took kept in timings.json."""

    def __init__(self, cfg: ExperimentConfig, argv: list[str]):
        self.cfg, self.argv, self.plan = cfg, argv, Plan(cfg)
        self.root = self.plan.root
        self.root.mkdir(parents=True, exist_ok=True)
        self.timings_file = self.root / "timings.json"
        self.timings = json.loads(self.timings_file.read_text()) if self.timings_file.exists() else {}
        self.jobs = Jobs(cfg.jobs, tick=self.timed)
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
        from ..nodes.config import RecordConfig
        from ..nodes.recording import RecordStopped, run as record

        for i, chunk in enumerate(self.plan.chunks):
            part = self.plan.demos / f"part{i}"
            if (part / "DONE").exists():
                continue
            if part.exists():  # an interrupted chunk: set aside (never deleted), record it again
                aside = part.with_name(f"{part.name}.interrupted-{time.strftime('%Y%m%d-%H%M%S')}")
                part.rename(aside)
                say(f"{part} was interrupted: kept as {aside}, recording it again")
            say(f"record {len(chunk)} levels x {self.cfg.demos_per_level} into {part} "
                f"({i + 1}/{len(self.plan.chunks)})")
            t0 = time.perf_counter()
            try:
                done = record(RecordConfig(levels=list(chunk), episodes=self.cfg.demos_per_level,
                                           workers=self.cfg.record_workers, out=str(part), seed_start=TRAIN_SEED_START),
                              progress=False)
                print(done.lines(), flush=True)
            except RecordStopped as exc:
                raise RuntimeError(f"recording {part} failed: {exc}") from None
            if done.status:
                raise RuntimeError(f"recording {part} failed ({done.warning() or f'status {done.status}'}); its logs "
                                   f"are in {part / 'logs'}")
            (part / "DONE").write_text("")
            self.timed("record", time.perf_counter() - t0)

    # -- 2. segment --------------------------------------------------------------------------------------
    def segment(self) -> None:
        from ..segment.config import SegmentConfig
        from ..data.segmenting import SegmentStopped, run as segment_bags

        backends = ["rules"] + (["expert"] if "last-expert-subgoals" in self.cfg.methods else [])
        t0 = time.perf_counter()
        for backend in backends:
            try:
                print(segment_bags(SegmentConfig(bags=list(map(str, self.plan.bags())), backend=backend), progress=False)
                      .lines())
            except SegmentStopped as exc:
                raise RuntimeError(f"segmenting {self.plan.demos} ({backend}) failed: {exc}") from None
        self.timed("segment", time.perf_counter() - t0)

    # -- 3. train, 4. validate, 5. evaluate, 6. online RL ------------------------------------------------
    def _finish(self, folder: Path, stage: str):
        """A job's `done`: its DONE mark, and its time added to the stage's."""
        return lambda dt: ((folder / "DONE").write_text(f"{dt:.0f}\n"), self.timed(stage, dt))

    def _each(self, stage: str, runs: list, argv_of) -> None:
        """Every run not yet DONE as a job of `stage` (its log <stage>.log in its folder), then wait for all."""
        for r in runs:
            if not (r.folder / "DONE").exists():
                self.jobs.run(f"{stage} {r.name}", argv_of(r), r.folder / f"{stage}.log",
                              done=self._finish(r.folder, stage), finished=(r.folder / "DONE").exists)
        self.jobs.wait()

    def train(self, runs: list[TrainRun]) -> None:
        self._each("train", runs, self.plan.train_argv)

    def evaluate(self, kind: str, todo: list[tuple[TrainRun, list[int]]]) -> None:
        for run, epochs in todo:
            out = self.plan.evaluation(kind, run, epochs)
            if (out / "episodes.jsonl").exists():
                continue
            self.jobs.run(f"{kind} {run.name} (epochs {', '.join(map(str, epochs))})",
                          self.plan.eval_argv(kind, run, epochs), log_of(out),
                          done=lambda dt, kind=kind: self.timed(kind, dt), finished=(out / "episodes.jsonl").exists,
                          # an interrupted evaluation: derived data, made again (under the job's lock)
                          prepare=lambda out=out: out.exists() and shutil.rmtree(out))
        self.jobs.wait()

    def rl(self, todo: list[RLRun]) -> None:
        self._each("rl", todo, self.plan.rl_argv)

    # -- where it stands ---------------------------------------------------------------------------------
    def status(self) -> None:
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

        def epoch(r: TrainRun) -> str:
            try:
                rows = (r.folder / "metrics.csv").read_text().strip().splitlines()[1:]
            except OSError:
                return ""
            return f"epoch {rows[-1].split(',', 1)[0]} of {r.settings['epochs']}" if rows else ""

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
            return [(r.name, (r.folder / "DONE").exists(), r.folder / "train.log", epoch(r)) for r in rs]

        def evaluated(pairs):
            return [(r.name, (out / "episodes.jsonl").exists(), log_of(out), "")
                    for r, out in pairs]

        cfg = self.cfg
        print(f"experiment in {self.root}: methods {', '.join(cfg.methods)}")
        print(f"record    {len(self.plan.bags())} of {len(self.plan.chunks)} chunks of training levels recorded")
        runs = self.plan.runs()
        show("train", trained(runs))
        val = [(r, self.plan.evaluation("val", r, cfg.snapshots)) for r in runs]
        show("validate", evaluated(val))
        if not all((out / "episodes.jsonl").exists() for _, out in val):
            print("evaluate  after validation: it chooses each method's training length and LAST's variant")
            print("rl        after validation" if cfg.rl_tasks else "rl        none (no --rl-tasks)")
        else:
            choice = self.plan.choose(runs)
            print(f"chosen    LAST with {variant_text(choice['variant'])}")
            if choice["variant"] != DEFAULT_VARIANT:
                runs = self.plan.runs(choice["variant"])  # its seeds, trained and validated after the choice
                seeds = [r for r in runs if r.method == "last" and r.variant == choice["variant"]]
                show("train", trained(seeds))
                show("validate", evaluated([(r, self.plan.evaluation("val", r, cfg.snapshots)) for r in seeds]))
            show("evaluate", evaluated([(r, self.plan.evaluation("eval", r, e)) for r, e in self.plan.chosen(runs, choice)]))
            rl = self.plan.rl_runs(runs, choice) if cfg.rl_tasks else []
            if rl:
                show("rl", [(r.name, (r.folder / "DONE").exists(), r.folder / "rl.log", "") for r in rl])
            else:
                print("rl        none (no --rl-tasks)")
        results = results_path(cfg)
        written = results.exists() and time.strftime("written %Y-%m-%d %H:%M", time.localtime(results.stat().st_mtime))
        print(f"report    {results}: {written or 'not written yet'}")
        from .report import wall_time

        if self.timings:
            print(f"time      {wall_time(self.timings) / 60:.0f} min of wall time so far, over "
                  f"{len(self.timings.get('sittings', {}))} sitting(s)")

    # -- the whole ---------------------------------------------------------------------------------------
    def main(self) -> Path:
        """Every stage in turn; the report written."""
        say(f"experiment in {self.root}: {len(self.plan.levels)} training levels x {self.cfg.demos_per_level}, "
            f"methods {', '.join(self.cfg.methods)}, {self.cfg.epochs} epochs (snapshots "
            f"{', '.join(map(str, self.cfg.snapshots))}), size {self.cfg.size}, device {self.cfg.device}")
        with self.exclusive("data"):  # one recorder and segmenter per root
            self.stage("== 1. record"), self.record()
            self.stage("== 2. segment"), self.segment()
        runs = self.plan.runs()
        table1, study = [r for r in runs if not r.study], [r for r in runs if r.study]
        if not all((r.folder / "DONE").exists() for r in study):
            # Table 1 with App. E's LAST first, so a run stopped during the variant study has its table
            # (once the study is trained, the report below follows at once: it is written once, not twice)
            self.stage(f"== 3. train: Table 1's {len(table1)} runs, then the variant study's {len(study)}")
            self.train(table1)
            self.stage("== 4. validate"), self.evaluate("val", [(r, self.cfg.snapshots) for r in table1])
            self.table(table1, self.plan.choose(table1), pending=study)
        self.stage(f"== 3. train: {len(runs)} runs"), self.train(runs)
        self.stage("== 4. validate"), self.evaluate("val", [(r, self.cfg.snapshots) for r in runs])
        choice = self.plan.choose(runs)
        if choice["variant"] != DEFAULT_VARIANT:  # LAST's seeds for the variant chosen
            runs = self.plan.runs(choice["variant"])
            say(f"LAST with {variant_text(choice['variant'])} chosen on validation: training its seeds"), self.train(runs)
            self.evaluate("val", [(r, self.cfg.snapshots) for r in runs])
            choice = self.plan.choose(runs)
        return self.table(runs, choice, self.plan.rl_runs(runs, choice))

    def table(self, runs: list[TrainRun], choice: dict, rl: list[RLRun] = (), pending: list[TrainRun] = ()) -> Path:
        """Evaluate the chosen snapshots, run RL, write the report (`pending`: runs still to come); its path."""
        self.stage("== 5. evaluate"), self.evaluate("eval", self.plan.chosen(runs, choice))
        if rl:
            self.stage(f"== 6. online RL: {len(rl)} runs"), self.rl(rl)
        self.stage("== 7. report")
        from .report import Sitting, write_results

        path = write_results(self.plan, Sitting(self.argv, self.timings), runs, choice, list(rl), list(pending))
        say(f"written {path}" + (f": Table 1 so far, the {len(pending)} runs of LAST's variant study to come"
                                 if pending else ""))
        return path


def run(cfg: ExperimentConfig, argv: list[str]) -> Path | None:
    """last-experiment after parsing: every stage, each said as it goes, and the report's path; with
    cfg.status, where each stage stands (None). RuntimeError or ValueError say why a stage could not go on,
    every finished job kept; on KeyboardInterrupt the running jobs are stopped first, and the interrupt
    comes through with their names as its args."""
    exp = Experiment(cfg, argv)
    try:
        return exp.status() if cfg.status else exp.main()
    except KeyboardInterrupt:
        raise KeyboardInterrupt(*exp.jobs.stop()) from None
