"""The experiment's job scheduler: subprocesses side by side, each under a lock, so that two
last-experiment sittings on one root never run a job twice or delete one in progress."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..outputs import try_lock


def say(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)


@dataclass
class Job:
    """A command to run as job `name`, its output appended to `log`; `finished()` says it is done already,
    `prepare()` runs first under its lock, `done(seconds)` after it succeeds. Once started: its process, when
    it started and the lock it holds."""
    name: str
    argv: list[str]
    log: Path
    done: Callable[[float], object] | None = None
    finished: Callable[[], bool] = lambda: False
    prepare: Callable[[], object] | None = None
    proc: subprocess.Popen | None = None
    started: float = 0.0
    lock: object = None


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
        self.running: list[Job] = []
        self.waiting: list[Job] = []
        self.failed: list[str] = []

    def run(self, name: str, argv: list[str], log: Path, done=None, finished=None, prepare=None) -> None:
        """Run `argv` as job `name` unless `finished()` says it is done (see Job)."""
        while len(self.running) >= self.n:
            self._reap()
        log.parent.mkdir(parents=True, exist_ok=True)
        job = Job(name, argv, log, done, finished or (lambda: False), prepare)
        lock = self._lock(log)
        if lock is None:
            say(f"wait  {name}: another last-experiment on this root is running it")
            self.waiting.append(job)
        else:
            self._start(job, lock)

    @staticmethod
    def _lock(log: Path):
        return try_lock(log.with_name(log.name + ".lock"))

    def _start(self, job: Job, lock) -> None:
        if job.finished():  # done by another process since it was asked for
            lock.close()
            say(f"done  {job.name} (by another last-experiment)")
            return
        if job.prepare is not None:
            job.prepare()
        env = {**os.environ, "OMP_NUM_THREADS": self.threads, "MKL_NUM_THREADS": self.threads}
        out = open(job.log, "a")  # appended: what an earlier sitting's run of the job printed is kept
        out.write(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} last-experiment: {job.name}\n")
        out.flush()
        job.proc = subprocess.Popen(job.argv, stdout=out, stderr=subprocess.STDOUT, env=env, pass_fds=(lock.fileno(),))
        out.close()  # the child has its own
        say(f"start {job.name} (pid {job.proc.pid})")  # once it exists: a reader may take the line for the process
        job.started, job.lock = time.perf_counter(), lock
        self.running.append(job)

    def _reap(self, block: bool = True) -> None:
        """Wait until a running job ends or a waited-for one is free (not at all with block=False)."""
        while True:
            for job in list(self.waiting):
                if len(self.running) >= self.n:
                    break
                lock = self._lock(job.log)
                if lock is not None:
                    self.waiting.remove(job)
                    self._start(job, lock)
                    return
            for job in list(self.running):
                if job.proc.poll() is not None:
                    self.running.remove(job)
                    dt = time.perf_counter() - job.started
                    if job.proc.returncode:
                        self.failed.append(job.name)
                        tail = job.log.read_text().strip().splitlines()[-3:]
                        say(f"FAILED {job.name} (status {job.proc.returncode}, {dt:.0f} s): " + " | ".join(tail)
                            + f"; log {job.log}")
                    else:
                        say(f"done  {job.name} ({dt:.0f} s)")
                        if job.done is not None:
                            job.done(dt)
                    job.lock.close()  # after `done`: whoever takes the lock next sees the job finished
                    return
            if not block:
                return
            if self.tick is not None and time.monotonic() - self.ticked > 60:
                self.tick()
                self.ticked = time.monotonic()
            time.sleep(0.5)

    def stop(self, grace: float = 30.0) -> list[str]:
        """Interrupt every running job as Ctrl-C would (each CLI stops its nodes and keeps what it saved),
        kill what is left after `grace` seconds; the names of the jobs stopped."""
        for job in self.running:
            if job.proc.poll() is None:
                job.proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace
        for job in self.running:
            try:
                job.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                job.proc.kill()
                job.proc.wait()
        names = [job.name for job in self.running]
        for job in self.running:
            job.lock.close()
        self.running, self.waiting = [], []
        return names

    def wait(self) -> None:
        while self.running or self.waiting:
            self._reap()
        if self.failed:
            raise RuntimeError(f"{len(self.failed)} job(s) failed: {', '.join(self.failed)}")
