"""What every node shares: the protocol run() reads (LastNode), parameter tables with ranges and --help,
contract QoS as rclpy profiles, the model nodes' checkpoint parameters, a clean main()."""

from __future__ import annotations

import os
import re
import signal
import sys
import threading
from collections.abc import Callable

import numpy as np
from last_ros_msgs.msg import Observation
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.timer import Timer
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .. import contract
from ..outputs import checkpoint_problem
from .processes import PARENT_PID, exit_line, on_parent_gone


def qos_profile(topic: str) -> QoSProfile:
    q = contract.qos(topic)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST if q["history"] == "keep_last" else HistoryPolicy.KEEP_ALL,
        depth=q["depth"],
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if q["durability"] == "transient_local"
        else DurabilityPolicy.VOLATILE,
    )


class ParameterError(ValueError):
    """A node parameter that cannot work; reported at start-up."""


def declare(node, parameters: dict, writable=()) -> Callable[[str], object]:
    """Declare a node's PARAMETERS ({name: (default, description[, (low, high)])}); returns a getter. A range
    is part of the descriptor (ros2 param describe shows it), and a value outside it at start-up is a
    ParameterError naming the parameter and its value. A parameter is read once, at start-up, so it is
    read-only (`ros2 param set` is refused instead of answering "successful" and changing nothing), except
    the `writable` ones, which a managed node reads again at each configure."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    from rclpy.exceptions import InvalidParameterValueException

    for name, (default, text, *bounds) in parameters.items():
        descriptor = ParameterDescriptor(description=text, read_only=name not in writable)
        if bounds == [ONE_OR_LIST]:
            descriptor.dynamic_typing = True  # a value or a list of them: checked by one_or_list()
        elif bounds:
            low, high = bounds[0]
            if isinstance(default, float):
                descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high))]
            else:
                descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
        try:
            node.declare_parameter(name, default, descriptor)
        except InvalidParameterValueException as exc:  # outside its range
            given = re.search(r"value \((.*?)\) for parameter", str(exc))
            raise ParameterError(f"parameter {name}{'=' + given.group(1) if given else ''}: must be "
                                 f"{within(bounds[0])}") from None
    return lambda name: node.get_parameter(name).value


ONE_OR_LIST = "one or a list"  # a parameter that takes a value or a list of values of one type


def one_or_list(value, kind: type, name: str) -> list:
    """An ONE_OR_LIST parameter's value as a non-empty list of `kind`."""
    values = list(value) if isinstance(value, (list, tuple)) else [value]
    if not values or not all(isinstance(v, kind) and not isinstance(v, bool) for v in values):
        raise ParameterError(f"parameter {name}={value!r}: expected a {kind.__name__} or a list of them")
    return values


INT_MAX = 2**63 - 1  # an integer parameter is an int64
ANY = (0, INT_MAX)  # a count or a seed: 0 and up
POSITIVE = (1, INT_MAX)


def within(bounds) -> str:
    if bounds == ONE_OR_LIST:
        return "one or a list"
    low, high = bounds
    return f">= {low}" if high in (INT_MAX, float("inf")) else f"in [{low}, {high}]"


class StartupError(RuntimeError):
    """A node that cannot start; its reason is already logged."""


class LastNode(Node):
    """The protocol run() reads of a node: NAME, PARAMETERS (declared here, printed by --help), setup() (reads
    them and builds the node), `done` (the spin ends once it is set), `status` (the exit status) and finish()
    (after the spin, before shutdown: where a node closes its bag or prints its statistics).
    `self.param(name)` reads a parameter.

    A bad parameter, checkpoint or level in setup() is logged FATAL by the node itself (its full name, a
    timestamp, on /rosout like any other line) and ends in StartupError."""

    NAME = ""
    PARAMETERS: dict = {}
    CONFIGURED: tuple = ()  # parameters a ManagedNode reads at each configure: writable while unconfigured

    def __init__(self):
        super().__init__(self.NAME)
        self.done, self.status = False, 0
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        try:
            if self.get_parameter("use_sim_time").value:
                raise ParameterError("parameter use_sim_time:=true: refused. Nothing in a team publishes /clock "
                                     "(the bridge steps as fast as it is answered, not on a simulated clock), so "
                                     "every stamp would be 0 and a recorder could not pair frames with their "
                                     "observations; leave it false")
            self.param = declare(self, self.PARAMETERS, self.CONFIGURED)
            self.warn_unknown_parameters()
            self.setup()
        except (ParameterError, ParameterException, ValueError) as exc:
            self.get_logger().fatal(str(exc))
            self.destroy_node()
            raise StartupError(str(exc)) from None

    def setup(self) -> None:
        pass

    def warn_unknown_parameters(self) -> None:
        """ROS ignores a `-p` or params-file value for a parameter the node does not declare: a typo would
        change nothing, silently. Say so (a warning, not an error: a params file may hold a shared section)."""
        unknown = sorted(n for n in self._parameter_overrides if not self.has_parameter(n)
                         and not n.startswith("qos_overrides."))
        if unknown:
            self.get_logger().warning(f"ignoring unknown parameter(s) {', '.join(unknown)}; this node's: "
                                      f"{', '.join(self.PARAMETERS)}")

    def create_timer(self, timer_period_sec, callback, callback_group=None, clock=None, autostart=True):
        """Every timer of ours runs on the steady clock: they pace waits and timeouts in real seconds, whatever
        the ROS clock does."""
        return super().create_timer(timer_period_sec, callback, callback_group, clock or self._steady, autostart)

    def finish(self) -> None:
        pass

    def log_while_waiting(self, waiting_for: Callable[[], str]):
        """Log "waiting for <what>" every WAIT_LOG_S seconds for as long as `waiting_for()` names something, so
        a team that does not start says why; stop at the first empty answer. Returns the timer."""
        def say():
            what = waiting_for()
            if what:
                self.get_logger().info(f"waiting for {what}")
            else:
                timer.cancel()
        timer = self.create_timer(WAIT_LOG_S, say)
        return timer


WAIT_LOG_S = 5.0


class ManagedNode(LastNode, LifecycleNode):
    """A node that holds a model, managed the way nav2 manages its servers (a ROS 2 lifecycle node):

    - configure: read the CONFIGURED parameters and load (`configure()`; a bad checkpoint fails the
      transition, logged, and the node stays unconfigured);
    - activate: make the publishers and subscriptions and start answering (`activate()`);
    - deactivate: take them down again (`deactivate()`), so a bridge pauses before its next episode;
    - cleanup: free the model (`cleanup()`);
    - shutdown, from any state: all of that, and the process exits (a finalized node does nothing more).

    The CONFIGURED parameters (the checkpoint, its device, ...) can be set while the node is unconfigured
    and take effect at the next configure: a checkpoint is swapped by deactivate, cleanup, set, configure,
    activate, without a new process. In any other state a change is refused, never accepted and ignored.
    With `autostart` (the default: `ros2 run`, the launch files, last-eval) the node configures and
    activates itself at start and a failure to configure ends it with status 2; with autostart:=false it
    waits unconfigured for a manager (lifecycle_manager, `ros2 lifecycle set`) to drive the transitions."""

    def setup(self):
        self.held: list = []  # what activate() made, taken down by deactivate()
        self.starting = False  # in autostart's configure at start-up, whose failure ends the node
        self.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, params):
        from rcl_interfaces.msg import SetParametersResult

        state = self._state_machine.current_state[1]  # (id, label); rclpy has no public getter
        names = ", ".join(p.name for p in params if p.name in self.CONFIGURED)
        if names and state != "unconfigured":
            return SetParametersResult(successful=False, reason=f"{names}: read at configure: deactivate and "
                                       f"clean up first (the node is {state})")
        return SetParametersResult(successful=True)

    def hold(self, entity):
        self.held.append(entity)
        return entity

    def log_until_an_episode(self, first: Callable[[], str] = lambda: ""):
        """From activation until it begins an episode, log every few seconds what the node waits for: `first()`
        while that names something, then observations on its topic (of its run, if it keeps to one). The
        node's `order` (a Lockstep) and `run_id` say which."""
        topic, begun = self.resolve_topic_name(contract.OBSERVATION), self.order.episodes
        run = f" of run {self.run_id}" if self.run_id else ""
        self.hold(self.log_while_waiting(
            lambda: first() or ("" if self.order.episodes > begun else f"observations on {topic}{run}")))

    def observe_once_heard(self, answers: Publisher) -> None:
        """Subscribe to observations, last, once `answers` (the publisher of this node's answers) has
        `wait_for_subscribers` subscribers: what goes out before a subscriber matches is lost to it (a
        recorder would miss the first answers, a restarted node's included), and a bridge, which waits for
        the observation subscriptions, starts only then. `unheard()` says what it still waits for."""
        need = self.param("wait_for_subscribers")

        def check():
            if answers.get_subscription_count() >= need:
                timer.cancel()
                self.observing = True
                self.hold(self.create_subscription(Observation, contract.OBSERVATION, self.on_observation,
                                                   qos_profile(contract.OBSERVATION)))
        self.heard = answers
        timer = self.hold(self.create_timer(0.02, check))

    def unheard(self) -> str:
        """What observe_once_heard() waits for, for the waiting log; "" once observing."""
        pub = self.heard
        return "" if self.observing or pub is None else (
            f"{self.param('wait_for_subscribers')} subscriber(s) of {pub.topic_name} "
            f"({pub.get_subscription_count()} so far)")

    def on_configure(self, state):
        try:
            self.configure()
        except (ParameterError, ValueError) as exc:
            # FATAL where it ends the node (autostart's own configure at start-up), ERROR where it lives on
            (self.get_logger().fatal if self.starting else self.get_logger().error)(str(exc))
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state):
        self.observing, self.heard = False, None  # observe_once_heard() subscribes to observations
        self.activate()
        return super().on_activate(state)

    def on_deactivate(self, state):
        self._release()
        self.deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state):
        self.cleanup()
        return super().on_cleanup(state)

    def on_shutdown(self, state):
        """From any state (`state`: the one it leaves): every publisher, subscription and timer taken down,
        the model freed, and the process ends, as a finalized node does nothing more."""
        self._release()
        if state.label == "active":
            self.deactivate()
        if state.label in ("active", "inactive"):
            self.cleanup()
        self.get_logger().info(f"shut down from {state.label}: finalized, exiting")
        self.done = True
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        for entity in reversed(self.held):
            (self.destroy_timer if isinstance(entity, Timer) else self.destroy_publisher
             if isinstance(entity, Publisher) else self.destroy_subscription)(entity)
        self.held = []

    def configure(self) -> None:
        pass

    def activate(self) -> None:
        pass

    def deactivate(self) -> None:
        pass

    def cleanup(self) -> None:
        pass


MODEL_CONFIGURED = ("checkpoint", "device", "greedy", "window", "run_id", "wait_for_subscribers")  # read at configure


def model_parameters(checkpoint: str, greedy: str) -> dict:
    """The parameters of a node that runs a checkpoint's network (skill_node, policy_node)."""
    return {
        "checkpoint": ("", checkpoint),
        "device": ("cpu", "torch device: cpu, cuda, cuda:1, ..."),
        "greedy": (True, greedy),
        "window": (0, "causal attention span in steps; 0: the checkpoint's", ANY),
        "run_id": ("", "answer only this run's messages (a bridge's run_id; launch files and last-eval set it); "
                       "empty: each run from its first step 0 on"),
        "autostart": (True, "configure and activate at start; false: wait for a lifecycle manager"),
        "wait_for_subscribers": (1, "take observations only once this many subscribers (the bridge or policy_node, "
                                    "a recorder) have matched the topic of its answers: what goes out before a "
                                    "subscriber matches is lost to it", POSITIVE),
    }


def load_checkpoint_parameter(path: str, device: str, window: int = 0):
    """The `checkpoint` parameter as a last_ros.agent.Checkpoint, ready to act at once (the sentence
    encoder loaded, so the first new mission does not stall the loop); a bad one is a ParameterError."""
    if not path:  # before importing torch: a forgotten or missing checkpoint is said at once, not seconds later
        raise ParameterError("parameter checkpoint: required (a checkpoint.pt written by last-train)")
    if problem := checkpoint_problem(path):
        raise ParameterError(f"parameter checkpoint: {problem}")
    import torch

    from ..agent import Checkpoint
    from ..models.checkpoint import CheckpointError, device_problem

    if device_problem(device):
        raise ParameterError(f"parameter device={device!r}: {device_problem(device)}")
    torch.set_num_threads(1)  # one step of a small net: threads cost more than they give, beside other nodes
    try:
        ckpt = Checkpoint(path, device, window or None)
    except CheckpointError as exc:
        raise ParameterError(f"parameter checkpoint: {exc}") from None
    ckpt.goals.warm()
    return ckpt


def well_formed(msg) -> bool:
    """An Observation the models can read: a whole grid, a direction, a previous action in range. Anything
    else (a damaged or forged message) is ignored and counted, never a crash in the middle of a team."""
    return (len(msg.image) == IMAGE_SIZE and 0 <= msg.direction < 4
            and -1 <= msg.last_action < contract.NUM_ACTIONS)


IMAGE_SIZE = int(np.prod(contract.IMAGE_SHAPE))


def image_of(msg):
    """An Observation's grid as the (7, 7, 3) array the models read."""
    return np.asarray(msg.image, np.uint8).reshape(contract.IMAGE_SHAPE)


def usage(node_class) -> str:
    """What --help prints: the node's summary and its parameters with their defaults."""
    doc = (sys.modules[node_class.__module__].__doc__ or "").strip()
    exe = node_class.__module__.rsplit(".", 1)[-1]
    lines = [doc.split("\n\n")[0], "", f"usage: ros2 run last_ros {exe} [--ros-args -p name:=value ...]", "",
             "parameters:"]
    for name, (default, text, *bounds) in node_class.PARAMETERS.items():
        limits = f", {within(bounds[0])}" if bounds else ""
        lines.append(f"  {name:<22} {text} (default: {default!r}{limits})")
    return "\n".join(lines)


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
        while not stop and not node.done:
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
