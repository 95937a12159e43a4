"""lifecycle_manager: brings a team's managed nodes up in order, as nav2's lifecycle manager does.

Configures each of `node_names` in turn (a node loads its checkpoint there), then
activates each in turn, and exits 0 once all are active, or 1 naming the node and
the transition that failed (the node logs why) or the node whose lifecycle
service did not appear within `timeout_s`. Names are relative to the manager's
namespace, and must be unique on the graph, as ROS 2 asks of node names: two
nodes of one name share their lifecycle services, and a manager would move
both, or answer for one with the other's state. For nodes started with
autostart:=false:

    ros2 run last_ros policy_node --ros-args -r __ns:=/e0 -p autostart:=false -p checkpoint:=...

    ros2 run last_ros lifecycle_manager --ros-args -r __ns:=/e0 -p node_names:="['skill_node', 'policy_node']"

LifecycleClient drives the same transitions, and sets parameters, from a process that is not a node
of its own (last-eval on the graph, which swaps the checkpoint of its running model nodes).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState

from ..options import option
from .base import LastNode
from .parameters import ONE_OR_LIST, one_or_list
from .spin import main as node_main


# What a step asks for: the states that satisfy it.
TARGETS = {"configure": ("inactive", "active"), "activate": ("active",)}


@dataclass
class ManagerParameters:
    node_names: list = option(["skill_node", "policy_node"], "the managed nodes to bring up, in this order",
                              bounds=ONE_OR_LIST)
    timeout_s: float = option(60.0, "how long to wait for a node's lifecycle services and each answer",
                              bounds=(0.0, float("inf")))


class LifecycleManager(LastNode):
    NAME = "lifecycle_manager"
    PARAMETERS = ManagerParameters

    def setup(self):
        names = one_or_list(self.param("node_names"), str, "node_names")
        self.timeout_s = float(self.param("timeout_s"))
        self.steps = [(n, "configure") for n in names] + [(n, "activate") for n in names]
        self.change = {n: self.create_client(ChangeState, f"{n}/change_state") for n in names}
        self.state = {n: self.create_client(GetState, f"{n}/get_state") for n in names}
        self.future, self.asked, self.tried, self.since = None, "", False, time.monotonic()
        self.create_timer(0.02, self.tick)
        self.log_while_waiting(lambda: f"{self.resolve_service_name(self.steps[0][0] + '/change_state')}"
                               if self.steps and self.future is None else "")
        self.get_logger().info(f"bringing up {', '.join(names)}")

    def tick(self):
        """Each step brings a node to a state, not through a transition: it asks the node's state first, and
        again after a transition, so a node that is there already is not an error."""
        if self.ended or not self.steps:
            return self.finish_up()
        name, what = self.steps[0]
        if self.future is not None:
            if not self.future.done():
                if time.monotonic() - self.since > self.timeout_s:  # the node went, or hangs in its transition
                    self.fail(f"{name} did not answer ({self.asked}) within {self.timeout_s:g} s")
                return
            reply, self.future = self.future.result(), None
            if self.asked == "change":
                return self.ask(name, "state")  # success or not, its state says
            if reply.current_state.label in TARGETS[what]:
                self.steps.pop(0)
                self.tried, self.since = False, time.monotonic()
                return
            if self.tried:
                return self.fail(f"{name} failed to {what}: it is {reply.current_state.label} (its log says why)")
            self.tried = True
            return self.ask(name, "change", what)
        if not (self.change[name].service_is_ready() and self.state[name].service_is_ready()):
            if time.monotonic() - self.since > self.timeout_s:
                self.fail(f"no lifecycle service {self.resolve_service_name(name + '/change_state')} within "
                          f"{self.timeout_s:g} s: is {name} running, and managed?")
            return
        self.ask(name, "state")

    def ask(self, name: str, kind: str, transition: str = ""):
        self.asked, self.since = kind, time.monotonic()
        self.future = (self.change[name].call_async(ChangeState.Request(transition=Transition(label=transition)))
                       if kind == "change" else self.state[name].call_async(GetState.Request()))

    def finish_up(self):
        if not self.ended:
            self.get_logger().info(f"active: {', '.join(self.change)}")
            self.end()

    def fail(self, why: str):
        self.get_logger().error(why)
        self.end(failed=True)


class LifecycleClient:
    """Transitions and parameter changes of running managed nodes (fully qualified names), from the calling
    process: an rclpy context of its own without signal handlers (the caller's Ctrl-C stays its
    KeyboardInterrupt), one call to every node at once, each step answered by all within `timeout_s` or a
    RuntimeError naming the node."""

    def __init__(self, namespace: str = "", timeout_s: float = 60.0):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f"lifecycle_client_{os.getpid()}", namespace=namespace or "/",
                                      context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.timeout_s, self.clients = timeout_s, {}

    def start(self, names: list[str], params: dict) -> None:
        """Unconfigured nodes take `params` (a checkpoint, a run id: what they read at configure) and come up;
        after deactivate and cleanup, this swaps an active node's checkpoint without a new process
        (ManagedNode)."""
        self.set(names, params)
        self.transition(names, "configure")
        self.transition(names, "activate")

    def transition(self, names: list[str], label: str) -> None:
        request = ChangeState.Request(transition=Transition(label=label))
        for name, reply in zip(names, self._call(names, ChangeState, "change_state", request)):
            if not reply.success:
                raise RuntimeError(f"{name} failed to {label} (its log says why)")

    def set(self, names: list[str], params: dict) -> None:
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                    for k, v in params.items()])
        for name, reply in zip(names, self._call(names, SetParameters, "set_parameters", request)):
            refused = [r.reason for r in reply.results if not r.successful]
            if refused:
                raise RuntimeError(f"{name} refused its parameters: {refused[0]}")

    def nodes_in(self, namespace: str, among=None, wait_s: float = 3.0) -> list[str]:
        """The nodes on the graph in `namespace` or below it (full names; only those `among`, if given), as
        discovery finds them within `wait_s` (it stops once it has found one)."""
        root = "/" + namespace.strip("/")
        deadline, found = time.monotonic() + wait_s, []
        while not found and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
            names = [f"{ns.rstrip('/')}/{name}" for name, ns in self.node.get_node_names_and_namespaces()
                     if ns == root or ns.startswith(root + "/")]
            found = sorted(n for n in names if among is None or n in among)
        return found

    def _call(self, names, srv_type, service: str, request) -> list:
        deadline = time.monotonic() + self.timeout_s
        clients = []
        for name in names:
            key = (name, service)
            if key not in self.clients:
                self.clients[key] = self.node.create_client(srv_type, f"{name}/{service}")
            clients.append(self.clients[key])
        while not all(c.service_is_ready() for c in clients):
            self._spin(deadline, lambda: next(f"no service {c.srv_name}" for c in clients if not c.service_is_ready()))
        futures = [c.call_async(request) for c in clients]
        while not all(f.done() for f in futures):
            self._spin(deadline, lambda: next(f"{c.srv_name} did not answer" for c, f in zip(clients, futures)
                                              if not f.done()))
        return [f.result() for f in futures]

    def _spin(self, deadline: float, why) -> None:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{why()} within {self.timeout_s:g} s")
        self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def main(args=None):
    node_main(LifecycleManager, args)


if __name__ == "__main__":
    main()
