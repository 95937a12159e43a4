"""A node's process: init rclpy, build the node, bring a managed one up, spin until it is done or
interrupted, close and shut down with a bounded teardown, and leave at once (main)."""

from __future__ import annotations

import os
import signal
import sys
import threading

from rclpy.lifecycle import TransitionCallbackReturn

from .base import StartupError
from .lifecycle import ManagedNode
from .parameters import usage
from .processes import PARENT_PID, exit_line, on_parent_gone


def make_executor():
    """rclpy's C++ events executor where this rclpy has it: it dispatches a message in a fraction of the
    Python executor's time, which is much of a closed-loop step's cost outside the models (measured in
    bench/closed_loop.py). LAST_ROS_EXECUTOR=single picks the classic SingleThreadedExecutor."""
    if os.environ.get("LAST_ROS_EXECUTOR", "events") == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            pass
        else:
            return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor()


TEARDOWN_S = 5.0  # how long a node's DDS teardown may take once everything it owns is closed


def bounded_teardown(node, seconds: float = TEARDOWN_S) -> threading.Timer:
    """A timer that ends the process with the node's status if the teardown after finish() overruns. Fast DDS
    2.14 can deadlock destroying a participant (destroy_participant busy-waits in set_listener for a
    discovery callback that waits on a lock of its own): a recorder whose bag was closed and whole spun at
    100% CPU for minutes, and its launch never ended. By then everything the node owns is closed (finish(),
    the exit line), so leaving without the teardown loses nothing; the others see the node go at their
    lease's end instead of at once."""
    def expire():
        print(f"[WARN] [{node.NAME}]: the DDS teardown did not finish in {seconds:g} s (a middleware deadlock); "
              "exiting without it", file=sys.stderr, flush=True)
        try:
            sys.stdout.flush()
        finally:
            os._exit(node.status)
    timer = threading.Timer(seconds, expire)
    timer.daemon = True
    timer.start()
    return timer


def run(node_class, args=None, teardown_s: float = 0.0) -> int:
    """Init rclpy, build the node, spin until it is finished or interrupted, shut down.

    `-h` or `--help` before any --ros-args prints the node's parameters and
    exits, touching nothing. A ParameterError (or a level/seed error) at
    construction is one clear line and exit status 2. SIGINT, SIGTERM and SIGHUP
    only set a flag that ends the spin, so no exception lands in the middle of a
    callback (a bag write); then `node.finish()` runs (the recorder closes its
    bag there). `teardown_s`: the longest the DDS teardown after it may take
    (bounded_teardown; 0: unbounded).
    """
    argv = sys.argv[1:] if args is None else list(args)
    own = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if {"-h", "--help"} & set(own):
        print(usage(node_class))
        return 0
    import rclpy
    from rclpy.impl.implementation_singleton import rclpy_implementation
    from rclpy.signals import SignalHandlerOptions

    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda signum, frame: stop.append(signum))
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except rclpy_implementation.RCLError as exc:  # e.g. `-p name:=` with no value; there is no logger yet
        why = str(exc).split(", at ")[0].removeprefix("failed to initialize rcl: ")
        print(f"[FATAL] [{node_class.NAME}]: bad --ros-args: {why}", file=sys.stderr, flush=True)
        return 2
    try:
        node = node_class()
    except StartupError:
        rclpy.shutdown()
        return 2
    if isinstance(node, ManagedNode) and node.param("autostart"):
        node.starting = True
        configured = node.trigger_configure()
        node.starting = False
        if configured != TransitionCallbackReturn.SUCCESS:
            node.destroy_node()
            rclpy.shutdown()
            return 2
        node.trigger_activate()
    executor = make_executor()
    executor.add_node(node)
    ended = False  # the spin ended, not a crash in a callback
    parent = int(os.environ.get(PARENT_PID, "0") or 0)  # set by whoever started it (nodes.processes)
    if parent:  # killed, it left us playing to no one: stop as on SIGTERM
        on_parent_gone(parent, lambda: (node.get_logger().warning(
            f"the process that started it (pid {parent}) is gone; stopping"), stop.append(signal.SIGTERM)))
    try:
        while not stop and not node.ended:
            executor.spin_once(timeout_sec=0.1)
        ended = True
    finally:
        node.finish()  # may set the status: an interrupted run says so
        if ended:  # before the teardown, which under load can take longer than a supervisor waits
            node.get_logger().info(exit_line(node.status))
        watchdog = bounded_teardown(node, teardown_s) if teardown_s else None
        executor.remove_node(node)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown()
        if watchdog:
            watchdog.cancel()
        # Finalization resets Python-function handlers to the default (kill), not SIG_IGN: a late
        # signal while the process exits must not turn a clean exit into a kill.
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_IGN)
    return node.status


def main(node_class, args=None):
    """A node's console script: run() it, then leave at once. Interpreter finalization of a process holding
    torch and rclpy takes 0.5 s idle and over 15 s on a loaded machine (garbage collection of the module
    graph, no code of ours), and launch escalates a SIGINT to SIGKILL after 5 s: a team that finished every
    episode would exit -9. Everything the node owns is closed by then (its bag in finish(), the ROS logs in
    rclpy.shutdown()), so only the standard streams need flushing."""
    status = run(node_class, args, TEARDOWN_S)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe has nothing left to lose
            pass
    os._exit(status)
