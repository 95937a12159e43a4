"""The model nodes' lifecycle (ManagedNode): configure loads, activate answers, deactivate and cleanup take
it down again, shutdown from any state ends the process; nav2's pattern for nodes that hold models."""

from __future__ import annotations

from collections.abc import Callable

from last_ros_msgs.msg import Observation
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.publisher import Publisher
from rclpy.timer import Timer

from .. import contract
from .base import LastNode
from .parameters import ParameterError
from .qos import qos_profile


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
        self.end()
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
