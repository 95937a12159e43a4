"""What every node shares: the protocol run() reads (LastNode), parameter tables with ranges and --help,
contract QoS as rclpy profiles, the model nodes' checkpoint parameters, a clean main()."""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .. import contract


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


def declare(node, parameters: dict) -> Callable[[str], object]:
    """Declare a node's PARAMETERS ({name: (default, description[, (low, high)])}); returns a getter. A range
    is part of the descriptor (ros2 param describe shows it), and a value outside it at start-up is a
    ParameterError naming the parameter and its value. Every parameter is read once, at start-up, so each
    is read-only: `ros2 param set` is refused instead of answering "successful" and changing nothing."""
    import re

    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    from rclpy.exceptions import InvalidParameterValueException

    for name, (default, text, *bounds) in parameters.items():
        descriptor = ParameterDescriptor(description=text, read_only=True)
        if bounds:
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


INT_MAX = 2**63 - 1  # an integer parameter is an int64
ANY = (0, INT_MAX)  # a count or a seed: 0 and up
POSITIVE = (1, INT_MAX)


def within(bounds: tuple) -> str:
    low, high = bounds
    return f">= {low}" if high in (INT_MAX, float("inf")) else f"in [{low}, {high}]"


class LastNode(Node):
    """The protocol run() reads of a node: PARAMETERS (declared here, printed by --help), `done` (the spin ends
    once it is set), `status` (the exit status) and finish() (after the spin, before shutdown: where a node
    closes its bag or prints its statistics). `self.param(name)` reads a parameter."""

    PARAMETERS: dict = {}

    def __init__(self, name: str):
        super().__init__(name)
        self.done, self.status = False, 0
        self.param = declare(self, self.PARAMETERS)

    def finish(self) -> None:
        pass


def model_parameters(checkpoint: str, greedy: str) -> dict:
    """The parameters of a node that runs a checkpoint's network (skill_node, policy_node)."""
    return {
        "checkpoint": ("", checkpoint),
        "device": ("cpu", "torch device: cpu, cuda, cuda:1, ..."),
        "greedy": (True, greedy),
        "window": (0, "causal attention span in steps; 0: the checkpoint's", ANY),
    }


def load_checkpoint_parameter(path: str, device: str, window: int = 0):
    """The `checkpoint` parameter as a last_ros.agent.Checkpoint, ready to act at once (the sentence
    encoder loaded, so the first new mission does not stall the loop); a bad one is a ParameterError."""
    import torch

    from ..agent import Checkpoint
    from ..models.checkpoint import CheckpointError

    if not path:
        raise ParameterError("parameter checkpoint: required (a checkpoint.pt written by last-train)")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ParameterError(f"parameter device={device!r}: CUDA is not available on this machine")
    torch.set_num_threads(1)  # one step of a small net: threads cost more than they give, beside other nodes
    try:
        ckpt = Checkpoint(path, device, window or None)
    except CheckpointError as exc:
        raise ParameterError(f"parameter checkpoint: {exc}") from None
    ckpt.goals.warm()
    return ckpt


def image_of(msg):
    """An Observation's grid as the (7, 7, 3) array the models read."""
    import numpy as np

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


def run(node_class, args=None) -> int:
    """Init rclpy, build the node, spin until it is finished or interrupted, shut down.

    `-h` or `--help` before any --ros-args prints the node's parameters and
    exits, touching nothing. A ParameterError (or a level/seed error) at
    construction is one clear line and exit status 2. SIGINT, SIGTERM and SIGHUP
    only set a flag that ends the spin, so no exception lands in the middle of a
    callback (a bag write); then `node.finish()` runs (the recorder closes its
    bag there).
    """
    argv = sys.argv[1:] if args is None else list(args)
    own = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if {"-h", "--help"} & set(own):
        print(usage(node_class))
        return 0
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.signals import SignalHandlerOptions

    stop = []
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda signum, frame: stop.append(signum))
    try:
        node = node_class()
    except (ParameterError, ParameterException, ValueError) as exc:
        print(f"[FATAL] [{os.path.basename(sys.argv[0])}]: {exc}", file=sys.stderr, flush=True)
        rclpy.shutdown()
        return 2
    executor = make_executor()
    executor.add_node(node)
    status = 0
    try:
        while not stop and not node.done:
            executor.spin_once(timeout_sec=0.1)
        status = node.status
    finally:
        node.finish()
        executor.remove_node(node)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown()
        # Finalization resets Python-function handlers to the default (kill), not SIG_IGN: a late
        # signal while the process exits must not turn a clean exit into a kill.
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_IGN)
    return status
