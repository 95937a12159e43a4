"""Start last_ros nodes as their own processes, the way `ros2 run` would.

Used by the CLIs and by launch_scripts/record_plain.py on machines without
ros2cli. The executable is `<prefix of last_ros>/lib/last_ros/<node>`, found
through the ament index exactly as `ros2 run last_ros <node>` finds it.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

PARENT_PID = "LAST_ROS_PARENT_PID"  # a node started by our tools stops when that process is gone (nodes/spin.run)
RECORDED = re.compile(r"recorded (\d+)/")  # the recorder's progress line
FINISHED = re.compile(r"finished: (\d+) episodes")  # the bridge's closing line
DECLARED = re.compile(r"\]: exiting with status (-?\d+)$")  # every node's last word before its teardown
# the bridge's warning of an episode the policy did not play to its end: no answer, or a restarted node's
STARVED = re.compile(r"\((\S+) seed (\d+)\) truncated at step \d+: (no action within|a model node that did not see)")


STOPPED_S = 5  # a node stopped by a signal this long is reported, not waited on (a state, not a guess)
BRIDGE_STALL_S = 90  # a bridge silent and idle this long is hung (its own action timeout logs within 30 s)

# Set by the test suite (tests/conftest.py) to the test that runs, for a test outside its `ros` tier: no node may
# start there, nor in any process the test starts, so the fast tier never waits on DDS or the bot unnoticed.
OUTSIDE_ROS_TIER = "LAST_ROS_TEST_OUTSIDE_ROS_TIER"


def executable(node: str) -> Path:
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    if os.environ.get(OUTSIDE_ROS_TIER):
        raise RuntimeError(f"{node} not started: {os.environ[OUTSIDE_ROS_TIER]} starts nodes, so it belongs to "
                           "the ros tier (mark it pytest.mark.ros)")
    try:
        prefix = get_package_prefix("last_ros")
    except (PackageNotFoundError, KeyError, ValueError) as exc:
        raise RuntimeError("last_ros is not in the ament index (AMENT_PREFIX_PATH): build the workspace with "
                           "colcon and source install/setup.bash, or use ./last run ...") from exc
    path = Path(prefix) / "lib" / "last_ros" / node
    if not path.is_file():
        raise RuntimeError(f"{path} missing: rebuild with colcon")
    return path


def ros_value(value) -> str:
    """A parameter value as `-p name:=value` expects it (YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(ros_value(v) for v in value) + "]"
    if isinstance(value, str):
        return "'" + value.replace("'", "''") + "'"
    return str(value)


class NodeProcess:
    """One node in its own process; its output goes to a log file and, line by line, to `on_line`."""

    def __init__(self, node: str, namespace: str = "", params: dict | None = None, log: Path | None = None,
                 on_line: Callable[[str], None] | None = None, env: dict | None = None, pass_fds=()):
        """`pass_fds`: open files the node inherits (a folder's lock, held until the last of them is gone).
        The node stops by itself if this process dies (nodes.spin.run watches for it)."""
        args = [str(executable(node)), "--ros-args"]
        namespace = "/" + namespace.strip("/") if namespace.strip("/") else ""  # __ns:= wants it absolute
        if namespace:
            args += ["-r", f"__ns:={namespace}"]
        for name, value in (params or {}).items():
            args += ["-p", f"{name}:={ros_value(value)}"]
        self.name = f"{namespace.strip('/') + '/' if namespace else ''}{node}"
        self.lines: list[str] = []
        self.exited: float | None = None
        self.killed = False  # stop() had to SIGKILL it
        self._log = open(log, "a") if log else None
        self._on_line = on_line
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     bufsize=1, env={**os.environ, **(env or {}), PARENT_PID: str(os.getpid())},
                                     pass_fds=tuple(pass_fds))
        self._sign, self._alive_at, self._stopped_at = None, time.monotonic(), None  # for stalled()
        self._reader = threading.Thread(target=self._pump, daemon=True)
        self._reader.start()

    def _pump(self):
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            if self._log:
                self._log.write(line + "\n")
                self._log.flush()
            if self._on_line:
                self._on_line(line)

    def poll(self):
        code = self.proc.poll()
        if code is not None and self.exited is None:
            self.exited = time.monotonic()  # when first seen gone
        return code

    def wait(self, timeout: float | None = None) -> int:
        code = self.proc.wait(timeout)
        self._reader.join(5)
        if not self._reader.is_alive():
            self.proc.stdout.close()
        if self._log:
            self._log.close()
            self._log = None
        return code

    def _stat(self) -> list[str] | None:
        """/proc/<pid>/stat's fields after the command name (which may hold spaces): state first, utime and
        stime at 11 and 12; None where there is none."""
        try:
            return Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None

    def stalled(self, limit_s: float) -> str:
        """Why it looks hung, or "": stopped by a signal (SIGSTOP, a debugger) for STOPPED_S, or neither a line
        of output nor any CPU time for `limit_s` (a running node spins its executor: it always uses some).
        Call it while waiting on the node; it reads /proc, and says "" where there is none."""
        fields = self._stat()
        if fields is None:
            return ""
        now, state, cpu = time.monotonic(), fields[0], int(fields[11]) + int(fields[12])  # utime + stime
        if (len(self.lines), cpu) != self._sign:
            self._sign, self._alive_at = (len(self.lines), cpu), now
        self._stopped_at = (self._stopped_at or now) if state in "Tt" else None
        if self._stopped_at is not None and now - self._stopped_at > STOPPED_S:
            return f"stopped by a signal for {STOPPED_S} s (SIGSTOP?)"
        if now - self._alive_at > limit_s:
            return f"no output and no CPU time for {limit_s:.0f} s: hung"
        return ""

    def interrupt(self):
        """SIGINT; a node stopped by a signal (SIGSTOP, a debugger) is continued after it, so that it closes
        what it holds (a bag) and exits, instead of sitting out the grace of stop() and being killed."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            fields = self._stat()
            if fields is not None and fields[0] in "Tt":
                self.proc.send_signal(signal.SIGCONT)

    def stop(self, grace: float = 10.0) -> int:
        """SIGINT, then SIGKILL if it has not exited within `grace` seconds; its `status`."""
        self.interrupt()
        try:
            self.wait(grace)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.killed = True
            self.wait()
        return self.status

    @property
    def status(self) -> int | None:
        """Its exit status (None while it runs); see exit_status."""
        return exit_status(self.proc.poll(), self.lines, self.killed)


def exit_line(status: int) -> str:
    """What a node logs once its work is closed (nodes/spin.run), before its teardown."""
    return f"exiting with status {status}"


def exit_status(code: int | None, lines: list[str], killed: bool) -> int | None:
    """A node's exit status: its process's, except where our stop() killed it after it logged the status
    it would exit with (exit_line): then its work was closed (bag, statistics) and the kill cut short only
    its teardown (DDS, the interpreter), which under load can outlast the grace; the declared status
    stands."""
    declared = last_match(DECLARED, lines) if killed and code is not None else None
    return int(declared.group(1)) if declared else code


def finish_pair(bridge: NodeProcess, rec: NodeProcess, recorded: Callable[[], int], say=None) -> int:
    """Wait for a bridge, let its recorder take what it finished, close the bag; 0 if both succeeded.

    A recorder that dies first (a bad bag folder, a crash) would leave the
    bridge waiting for a subscriber forever: the bridge is stopped then.
    `recorded()` is the recorder's count of complete episodes so far.
    """
    say = say or (lambda text: print(text, file=sys.stderr))
    stopped = False  # the bridge stopped here because its recorder ended: the recorder's failure, not its own
    hung = ""
    while bridge.poll() is None:
        if rec.poll() is not None:
            bridge.stop()
            stopped = True
            break
        hung = bridge.stalled(BRIDGE_STALL_S)
        if hung:
            bridge.stop()
            break
        time.sleep(0.05)
    status = 0
    bridge.wait()
    if hung or (bridge.status != 0 and not stopped):
        status = 1
        say(f"{bridge.name} {hung}; stopped it" if hung else f"{bridge.name} exited with status {bridge.status}")
        rec.stop()  # nothing more will come; it keeps what it has
    m = last_match(FINISHED, bridge.lines)
    deadline = time.monotonic() + 30
    while rec.poll() is None and time.monotonic() < deadline:
        if m is not None and recorded() >= int(m.group(1)):
            # It has every episode the bridge finished and is closing its bag (or, if a level was
            # abandoned, waits for more than will come): give it a moment, then stop it cleanly.
            grace = time.monotonic() + 5
            while rec.poll() is None and time.monotonic() < grace:
                time.sleep(0.05)
            if rec.poll() is None:
                rec.stop()
            break
        time.sleep(0.05)
    if rec.poll() is None:
        say(f"{rec.name} did not get all episodes in 30 s; stopping it")
        rec.stop()
        status = 1
    rec.wait()
    if rec.status != 0:
        status = 1
        error = [x for x in rec.lines if "[ERROR]" in x or "[FATAL]" in x][-1:]  # its own word on why, if it said
        tail = "\n".join(error or rec.lines[-3:])
        say(f"{rec.name} exited with status {rec.status}" + (", and its bridge was stopped" if stopped else "")
            + f"\n{tail}")
    elif rec.killed:
        say(f"{rec.name} closed its bag and declared status 0, then was slow to exit and was killed: its recording "
            "stands")
    return status


def last_match(pattern: re.Pattern, lines: list[str]) -> re.Match | None:
    """The match of `pattern` in the last of a node's output lines that has one."""
    return next(filter(None, map(pattern.search, reversed(lines))), None)


_signalled: list[int] = []  # the signal that ended the run, as stop_on_signals() saw it


def stop_on_signals():
    """SIGTERM and SIGHUP (what a service manager sends) end a run as Ctrl-C does: a KeyboardInterrupt
    in the main thread, so its children are stopped, its bags closed and its summary printed. Called as a
    CLI's first instruction, before it starts any node. SIGINT too is a KeyboardInterrupt even where the
    shell started us ignoring it (a background job): Python would otherwise keep it ignored."""
    def handler(signum, frame):
        _signalled.append(signum)
        raise KeyboardInterrupt

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def on_parent_gone(parent: int, then: Callable[[], None]) -> None:
    """Call `then` (from a thread of its own) once the process `parent` is no longer this one's parent: it
    died, and whatever it started is playing to no one. `parent` is the pid it had when it started us, so one
    killed before this runs is not missed."""
    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        then()

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def interrupted_status() -> int:
    """The exit status of a run a signal ended, as the shell reports one: 128 + the signal (130: Ctrl-C)."""
    return 128 + int(_signalled[-1] if _signalled else signal.SIGINT)


def stop_after_interrupt(nodes) -> None:
    """After Ctrl-C. Typed in a terminal, it already reached the nodes (one process group), and a
    second SIGINT would cut a recorder's bag close short: give them 5 s, then stop what is left. A
    SIGTERM or SIGHUP reached this process alone: they are stopped at once."""
    from_terminal = not _signalled and typed_in_terminal()
    deadline = time.monotonic() + (5 if from_terminal else 0)
    while time.monotonic() < deadline and any(n.poll() is None for n in nodes):
        time.sleep(0.05)
    for node in nodes:
        node.stop()  # SIGINT if still running, SIGKILL after 10 s


def typed_in_terminal() -> bool:
    """Whether we run in the foreground of a terminal, where Ctrl-C signals the whole process group."""
    try:
        with open("/dev/tty") as tty:
            return os.tcgetpgrp(tty.fileno()) == os.getpgrp()
    except OSError:
        return False
