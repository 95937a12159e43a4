"""Output folders and the files in them: one writer per folder, files replaced whole or not at all.

Two commands writing one `--out` at once (two last-train, say) would interleave their checkpoints and
summaries; `hold` lets the first have it and tells the second who has it. A file is written under a
name of its own and renamed over the old one (`write_whole`), so a kill, a full disk or a second writer
never leaves half a file where the whole one was, nor a temporary file behind.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
import time
import zipfile
from pathlib import Path


class FolderInUse(ValueError):
    """An output folder another running process holds."""


def try_lock(path: Path):
    """The open file `path` holding an exclusive flock, or None if another process holds it. The lock ends
    with the process (or its children, which inherit the file)."""
    f = open(path, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


CLOSING_S = 30  # how long hold() waits for the children of a holder that has ended


def _alive(holder: str) -> bool:
    """Whether the process a lock file names ("tool (pid N)") is running (True where none is named)."""
    import re

    m = re.search(r"\(pid (\d+)\)", holder)
    return m is None or os.path.exists(f"/proc/{m.group(1)}")


def hold(out: Path, tool: str):
    """Hold the folder `out` (made if missing) for this process, until it ends: FolderInUse naming the
    holder if another process holds it. Keep the returned file open while writing there. Temporary files
    a killed writer left there are removed."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / ".lock"
    f = try_lock(path)
    deadline = time.monotonic() + CLOSING_S
    while f is None and not _alive(path.read_text()) and time.monotonic() < deadline:
        # the holder has ended and only its children hold the lock (nodes of a stopped sitting, closing their
        # bags; they stop once their parent is gone): a rerun right after Ctrl-C waits for them, not refused
        time.sleep(0.2)
        f = try_lock(path)
    if f is None:
        holder = path.read_text().strip() or "another process"
        gone = "" if _alive(holder) else f" (ended; its children still hold it after {CLOSING_S} s)"
        raise FolderInUse(f"{out}: in use by {holder}{gone}; wait for it to end, or use another --out")
    f.truncate(0)
    f.write(f"{tool} (pid {os.getpid()})\n")
    f.flush()
    for stale in out.glob(".*.tmp"):  # what a writer killed mid-write left (write_whole's names): no one writes them now
        stale.unlink(missing_ok=True)
    return f


def write_whole(path: Path, data: bytes | memoryview) -> None:
    """`data` to a temporary file of its own beside `path`, synced, then renamed over `path`: atomic. On a
    failure (a full disk, a file-size limit) the temporary file goes and an OSError names the file, the
    reason and the free space of its disk."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with open(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise not_written(path, exc) from None


def not_written(path: Path, exc: OSError) -> OSError:
    """The one line for a write that failed: the file, the reason and the free space of its disk."""
    free = shutil.disk_usage(Path(path).parent).free / 2**20
    return OSError(f"{path}: not written ({exc.strerror or exc}); {free:.0f} MiB free on its disk")


def checkpoint_file(path: str | Path) -> Path:
    """The one rule for a checkpoint argument, wherever one is taken (last-eval, last-rl, the nodes): a
    file, or a training or RL output folder, meaning its checkpoint.pt."""
    path = Path(path)
    return path / "checkpoint.pt" if path.is_dir() else path


def checkpoint_problem(path: str | Path) -> str:
    """Why the checkpoint argument `path` cannot be a checkpoint, said without torch ("" if it may be one):
    missing, or not the zip archive torch.save writes. A node says so at once instead of after importing
    torch; load_checkpoint says the same."""
    path = checkpoint_file(path)
    if not path.is_file():
        return f"{path}: no such checkpoint"
    if not zipfile.is_zipfile(path):
        return f"{path}: not a loadable checkpoint (damaged, or not a torch file: not a zip archive)"
    return ""


__all__ = ["FolderInUse", "checkpoint_file", "checkpoint_problem", "hold", "not_written", "try_lock", "write_whole"]
