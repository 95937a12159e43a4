"""What a long run (last-train, last-rl) keeps as it goes, shared by both: its CSV logs, its TensorBoard writer,
and the CPU thread count a resumed run must keep to reproduce the uninterrupted one; and how a stage's run(cfg)
says it could not finish (Stopped)."""

from __future__ import annotations

import csv
from pathlib import Path


class Stopped(Exception):
    """A stage's run(cfg) that could not finish, what it had kept still kept; `status` is the exit status its
    command reports. Each stage raises its own subclass (RecordStopped, SegmentStopped, EvalStopped,
    FilmStopped), saying which statuses it uses."""

    def __init__(self, message: str, status: int):
        super().__init__(message)
        self.status = status


def restore_threads(threads: int | None, log) -> None:
    """Run on as many CPU threads as the run began with: a matrix product's sums are split by thread, so
    another count (torchrun sets OMP_NUM_THREADS=1; last-experiment gives each job its share) changes
    the last bits of every weight, and the resumed run would no longer be the uninterrupted one."""
    import torch

    if threads and threads != torch.get_num_threads():
        log(f"resuming on {threads} CPU thread(s) as the run began, not this environment's "
            f"{torch.get_num_threads()}: results depend on the count")
        torch.set_num_threads(threads)


def write_csv(path: Path, history: list[dict], fields=None) -> None:
    """Rows as a CSV, written whole; columns `fields`, default every row's keys in order of appearance (a
    value a row lacks is blank)."""
    keys = list(fields or dict.fromkeys(k for row in history for k in row))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(history)


def tensorboard(out: Path, purge_step: int | None = None):
    """A SummaryWriter on out/tensorboard (None without the tensorboard package); `purge_step`: the first step a
    resumed run logs, so that what an interrupted sitting logged from there on is dropped."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tensorboard"), purge_step=purge_step)
