"""The node base class (LastNode): the protocol that run() (nodes/spin.py) reads of every node of ours."""

from __future__ import annotations

from collections.abc import Callable

from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node

from .parameters import ParameterError, declare, fields


class StartupError(RuntimeError):
    """A node that cannot start; its reason is already logged."""


class LastNode(Node):
    """The protocol run() reads of a node: NAME, PARAMETERS (declared here, printed by --help), setup() (reads
    them and builds the node), `ended` (the spin ends once the node calls end()), `status` (the exit status:
    1 once the node calls fail() or end(failed=True), else 0) and finish() (after the spin, before
    shutdown: where a node closes its bag or prints its statistics). `self.param(name)` reads a parameter.

    A bad parameter, checkpoint or level in setup() is logged FATAL by the node itself (its full name, a
    timestamp, on /rosout like any other line) and ends in StartupError."""

    NAME = ""
    PARAMETERS: type  # a dataclass of option()s (nodes/parameters.py)
    CONFIGURED: tuple = ()  # parameters a ManagedNode reads at each configure: writable while unconfigured

    def __init__(self):
        super().__init__(self.NAME)
        self._ended, self._failed = False, False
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

    def end(self, failed: bool = False) -> None:
        """The node's work is over: the spin ends and finish() runs (with `failed`, the exit status is 1)."""
        self._ended = True
        if failed:
            self.fail()

    def fail(self) -> None:
        """The process will exit with status 1, whenever it ends."""
        self._failed = True

    @property
    def ended(self) -> bool:
        return self._ended

    @property
    def status(self) -> int:
        return int(self._failed)

    def warn_unknown_parameters(self) -> None:
        """ROS ignores a `-p` or params-file value for a parameter the node does not declare: a typo would
        change nothing, silently. Say so (a warning, not an error: a params file may hold a shared section)."""
        unknown = sorted(n for n in self._parameter_overrides if not self.has_parameter(n)
                         and not n.startswith("qos_overrides."))
        if unknown:
            self.get_logger().warning(f"ignoring unknown parameter(s) {', '.join(unknown)}; this node's: "
                                      f"{', '.join(name for name, *_ in fields(self.PARAMETERS))}")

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
