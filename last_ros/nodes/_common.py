"""What every node shares: contract QoS as rclpy profiles, and a clean main()."""

from __future__ import annotations

import os
import signal
import sys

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


def run(node_class, args=None) -> int:
    """Init rclpy, build the node, spin until it is finished or interrupted, shut down.

    A ParameterError (or a level/seed error) at construction is one clear line
    and exit status 2. SIGINT and SIGTERM only set a flag that ends the spin,
    so no exception lands in the middle of a callback (a bag write); then
    `node.finish()` runs (the recorder closes its bag there).
    """
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = []
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.append(signum))
    try:
        node = node_class()
    except (ParameterError, ParameterException, ValueError) as exc:
        print(f"[FATAL] [{os.path.basename(sys.argv[0])}]: {exc}", file=sys.stderr, flush=True)
        rclpy.shutdown()
        return 2
    executor = SingleThreadedExecutor()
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
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
    return status
