"""outputs.hold: one writer per folder, and a rerun right after a stopped one waits for that one's children."""

import subprocess
import sys
import time

import pytest

from last_ros.outputs import FolderInUse, hold

CHILD_HOLDS = """
import fcntl, os, subprocess, sys, time
f = open(sys.argv[1] + "/.lock", "a+")
fcntl.flock(f, fcntl.LOCK_EX)
f.truncate(0); f.write(f"last-record (pid {os.getpid()})\\n"); f.flush()
# a child that inherits the lock and outlives us by a second, as a node closing its bag does
subprocess.Popen([sys.executable, "-c", "import time; time.sleep(1.5)"], pass_fds=(f.fileno(),))
"""


def test_a_folder_whose_holder_ended_is_taken_once_its_children_let_go(tmp_path):
    """A last-demo stopped with Ctrl-C and run again at once was refused: the nodes of the stopped sitting,
    which inherit the lock, were still closing their bags."""
    subprocess.run([sys.executable, "-c", CHILD_HOLDS, str(tmp_path)], check=True, timeout=30)
    t0 = time.monotonic()
    f = hold(tmp_path, "last-record")
    assert 0.5 < time.monotonic() - t0 < 20
    assert "last-record (pid" in (tmp_path / ".lock").read_text()
    f.close()


def test_a_living_holder_is_refused_at_once_naming_it(tmp_path):
    f = hold(tmp_path, "last-train")
    child = subprocess.run([sys.executable, "-c", "import sys; from pathlib import Path; from last_ros.outputs "
                            "import hold; hold(Path(sys.argv[1]), 'last-train')", str(tmp_path)],
                           capture_output=True, text=True, timeout=60)
    assert child.returncode != 0 and "in use by last-train (pid" in child.stderr and "ended" not in child.stderr
    f.close()
    g = hold(tmp_path, "a")  # free again: taken at once; and asked again while held, refused at once
    with pytest.raises(FolderInUse, match="in use by a \\(pid"):
        hold(tmp_path, "b")
    g.close()
