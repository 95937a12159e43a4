"""lifecycle_manager: brings a team's managed nodes up in order, as nav2's lifecycle manager does.

Configures each of `node_names` in turn (a node loads its checkpoint there), then
activates each in turn, and exits 0 once all are active, or 1 naming the node and
the transition that failed (the node logs why) or the node whose lifecycle
service did not appear within `timeout_s`. Names are relative to the manager's
namespace. The launch files, eval_plain.py and last-eval start one per team,
with the model nodes at autostart:=false.

    ros2 run last_ros lifecycle_manager --ros-args -r __ns:=/e0 -p node_names:="['skill_node', 'policy_node']"
"""

from __future__ import annotations

import time

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState

from ._common import LastNode, ONE_OR_LIST, one_or_list
from ._common import main as node_main


class LifecycleManager(LastNode):
    NAME = "lifecycle_manager"
    PARAMETERS = {
        "node_names": (["skill_node", "policy_node"], "the managed nodes to bring up, in this order", ONE_OR_LIST),
        "timeout_s": (60.0, "how long to wait for a node's lifecycle service", (0.0, float("inf"))),
    }

    def setup(self):
        names = one_or_list(self.param("node_names"), str, "node_names")
        self.timeout_s = float(self.param("timeout_s"))
        self.steps = [(n, "configure") for n in names] + [(n, "activate") for n in names]
        self.managed = {n: self.create_client(ChangeState, f"{n}/change_state") for n in names}
        self.future, self.since = None, time.monotonic()
        self.create_timer(0.02, self.tick)
        self.log_while_waiting(lambda: f"{self.resolve_service_name(self.steps[0][0] + '/change_state')}"
                               if self.steps and self.future is None else "")
        self.get_logger().info(f"bringing up {', '.join(names)}")

    def tick(self):
        if self.done:
            return
        if self.future is not None:
            if not self.future.done():
                if time.monotonic() - self.since > self.timeout_s:  # the node went, or hangs in its transition
                    self.fail(f"{self.steps[0][0]} did not answer {self.steps[0][1]} within {self.timeout_s:g} s")
                return
            name, what = self.steps.pop(0)
            reply, self.future, self.since = self.future.result(), None, time.monotonic()
            if reply is None or not reply.success:
                return self.fail(f"{name} failed to {what} (its log says why)")
        if not self.steps:
            self.get_logger().info(f"active: {', '.join(self.managed)}")
            self.done = True
            return
        name, what = self.steps[0]
        if not self.managed[name].service_is_ready():
            if time.monotonic() - self.since > self.timeout_s:
                self.fail(f"no lifecycle service {self.resolve_service_name(name + '/change_state')} within "
                          f"{self.timeout_s:g} s: is {name} running, and managed?")
            return
        self.future, self.since = self.managed[name].call_async(ChangeState.Request(transition=Transition(label=what))), \
            time.monotonic()

    def fail(self, why: str):
        self.get_logger().error(why)
        self.status, self.done = 1, True


def main(args=None):
    node_main(LifecycleManager, args)


if __name__ == "__main__":
    main()
