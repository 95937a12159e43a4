"""policy_node: the low-level policy pi on the ROS graph.

For each step of its bridge it joins the observation and skill_node's `skill`
by (episode, step), runs one step of pi (last_ros.agent.LowLevel) and
publishes the `action` that answers that step. A checkpoint without skills
(BC) acts on observations alone. It follows one episode at a time from step
0: restarted in the middle of one of its run's episodes (`run_id` set), it
answers that episode once with a `contract.CANNOT_JOIN` action, so the bridge
ends it at once, and plays from the next; a skill_node restarted so says it
in a Skill (`cannot_join`), which this node passes on the same way. Stale, duplicate and out-of-order
observations and skills are ignored and counted.
"""

from __future__ import annotations
from dataclasses import dataclass

from last_ros_msgs.msg import Action, Observation, Skill

from .. import contract
from ..options import option
from .lifecycle import ManagedNode
from .model import MODEL_CONFIGURED, ModelParameters, image_of, load_checkpoint_parameter, well_formed
from .qos import qos_profile
from .spin import main as node_main
from .lockstep import CURRENT, NEW, UNSEEN, Lockstep


@dataclass
class PolicyNodeParameters(ModelParameters):
    greedy: bool = option(True, "the most likely action; false samples it (seeded by each episode's seed)")


class PolicyNode(ManagedNode):
    NAME = "policy_node"
    PARAMETERS = PolicyNodeParameters
    CONFIGURED = MODEL_CONFIGURED

    def setup(self):
        super().setup()
        self.order = Lockstep()
        self.obs: Observation | None = None  # the current step's observation, until its skill comes
        self.skill: dict[tuple[str, int, int], Skill] = {}  # skills that came before their observation
        self.action_pub = None
        self.declined: tuple[str, int] | None = None  # the (run, episode) last answered CANNOT_JOIN

    def configure(self):
        get = self.param
        ckpt = load_checkpoint_parameter(get("checkpoint"), get("device"), get("window"))
        self.low = ckpt.low_level(1, bool(get("greedy")))
        self.skills, self.run_id, self.goals, self.model = self.low.skills, get("run_id"), ckpt.goals, ckpt.digest
        self.get_logger().info(f"pi of {ckpt.path} ({ckpt.name}, epoch {ckpt.epoch}), "
                               f"{'with skills' if self.skills else 'no skills'}, "
                               f"{'greedy' if get('greedy') else 'sampled'}, {get('device')}")

    def activate(self):
        if self.skills:
            self.hold(self.create_subscription(Skill, contract.SKILL, self.on_skill, qos_profile(contract.SKILL)))
        self.ready_timer = self.hold(self.create_timer(0.02, self.offer_actions))
        skills = self.resolve_topic_name(contract.SKILL)
        self.log_until_an_episode(lambda: self.unheard() if self.action_pub else f"a publisher of {skills} "
                                  "(a skill_node)")

    def offer_actions(self):
        """A bridge waits for an action publisher: offer one once skill_node's skills can reach us, and take
        observations once the actions reach the bridge and a recorder."""
        if self.skills and self.count_publishers(self.resolve_topic_name(contract.SKILL)) == 0:
            return
        self.ready_timer.cancel()
        self.action_pub = self.hold(self.create_publisher(Action, contract.ACTION, qos_profile(contract.ACTION)))
        self.observe_once_heard(self.action_pub)

    def deactivate(self):
        self.action_pub, self.obs, self.skill = None, None, {}  # a bridge pauses before its next episode
        self.order.forget()

    def cleanup(self):
        self.low = self.goals = None

    def on_observation(self, msg: Observation):
        if self.run_id and msg.run_id != self.run_id:
            return self.order.ignore("foreign", "observation")  # another team's, on this namespace
        if not well_formed(msg):
            return self.order.ignore("malformed", "observation")
        if msg.terminated or msg.truncated:  # the episode ends here: nothing to answer
            if (msg.run_id, msg.episode_id) == (self.order.run, self.order.episode):
                self.obs, self.skill = None, {}
            return
        where = self.order.where(msg.episode_id, msg.step, msg.run_id)
        if where == NEW:
            self.order.begin(msg.episode_id, msg.run_id)
            self.low.reset(0, self.goals(msg.mission), msg.seed)
            self.skill = {key: s for key, s in self.skill.items() if key == (msg.run_id, msg.episode_id, 0)}
            self.obs = None
        elif where != CURRENT or (self.obs is not None and self.obs.step == msg.step):
            if where == UNSEEN and self.run_id and self.action_pub is not None and \
                    self.declined != (msg.run_id, msg.episode_id):
                self.declined = (msg.run_id, msg.episode_id)
                self.publish(msg, 0, contract.CANNOT_JOIN)  # the action is a placeholder: the bridge ends it
            return self.order.ignore(where if where != CURRENT else "duplicate", "observation")
        self.obs = msg
        self.act()

    def on_skill(self, msg: Skill):
        if self.run_id and msg.run_id != self.run_id:
            return self.order.ignore("foreign", "skill")
        if msg.cannot_join:  # skill_node restarted in this episode's middle: passed on, the bridge ends it
            if self.action_pub is not None and self.declined != (msg.run_id, msg.episode_id):
                self.declined = (msg.run_id, msg.episode_id)
                self.publish(msg, 0, contract.CANNOT_JOIN)
            return
        if not 0 <= msg.skill < self.low.K:
            return self.order.ignore("malformed", "skill")  # no such skill in this checkpoint
        key = (msg.run_id, msg.episode_id, msg.step)
        where = self.order.where(msg.episode_id, msg.step, msg.run_id)
        if where not in (CURRENT, NEW) or key in self.skill:
            return self.order.ignore("duplicate" if key in self.skill else where, "skill")
        self.skill[key] = msg
        self.act()

    def act(self):
        obs = self.obs
        if obs is None or self.action_pub is None:
            return
        skill = self.skill.pop((obs.run_id, obs.episode_id, obs.step), None) if self.skills else None
        if self.skills and skill is None:
            return  # its skill is still on the way
        action, _ = self.low.step(image_of(obs)[None], [obs.direction], *(([skill.skill], [skill.beta]) if skill
                                                                          else (None, None)))
        self.publish(obs, int(action[0]))
        self.obs = None
        self.order.answered()

    def publish(self, obs: Observation, action: int, source: str = "policy"):
        out = Action(episode_id=obs.episode_id, step=obs.step, run_id=obs.run_id, action=action, source=source,
                     model=self.model)
        out.stamp = self.get_clock().now().to_msg()
        self.action_pub.publish(out)
        self.get_logger().debug(f"episode {obs.episode_id} step {obs.step}: action {action} ({source})")

    def finish(self):
        self.get_logger().info(self.order.summary())


def main(args=None):
    node_main(PolicyNode, args)


if __name__ == "__main__":
    main()
