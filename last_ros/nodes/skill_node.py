"""skill_node: the high-level policy p on the ROS graph.

On each observation of its bridge it runs one step of p (last_ros.agent.HighLevel:
beta_1 = 1, the skill held until p terminates it, only kept skills) and
publishes `skill` (episode, step, k_t, beta_t, p(k_t | .), p(beta_t = 1 | .))
and `termination` (episode, step, beta_t, its probability). The observation
carries a_t-1, so no other topic is needed. It follows one episode at a time
from step 0: restarted in the middle of one of its run's episodes (`run_id`
set), it answers that episode once with a Skill that says `cannot_join`, which
policy_node passes on to the bridge as a `contract.CANNOT_JOIN` action, so the
bridge ends it at once, and it plays from the next. Stale, duplicate and
out-of-order observations are ignored and counted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from last_ros_msgs.msg import Observation, Skill, Termination

from .. import contract
from ..options import option
from .lifecycle import ManagedNode
from .model import MODEL_CONFIGURED, ModelParameters, image_of, load_checkpoint_parameter, well_formed
from .parameters import ParameterError
from .qos import qos_profile
from .spin import main as node_main
from .lockstep import CURRENT, NEW, STALE, UNSEEN, Lockstep


@dataclass
class SkillNodeParameters(ModelParameters):
    checkpoint: str = option("", "a last-train checkpoint.pt (a method with skills)")
    greedy: bool = option(True, "the most likely beta and k; false samples them (seeded by each episode's seed)")
    reload: bool = option(False, "read the checkpoint's p again at an episode's start when the file has changed "
                          "(how online RL over the graph hands its policy to the skill nodes)")


class SkillNode(ManagedNode):
    NAME = "skill_node"
    PARAMETERS = SkillNodeParameters
    CONFIGURED = (*MODEL_CONFIGURED, "reload")

    def setup(self):
        super().setup()
        self.order, self.reloads, self.path, self.reload = Lockstep(), 0, None, False
        self.last, self.answered_at = None, 0.0  # the Skill and Termination of the step answered last, and when
        self.declined: tuple[str, int] | None = None  # the (run, episode) last answered cannot_join

    def configure(self):
        get = self.param
        ckpt = load_checkpoint_parameter(get("checkpoint"), get("device"), get("window"))
        high = ckpt.high_level(1, bool(get("greedy")))
        if high is None:
            raise ParameterError(f"parameter checkpoint={get('checkpoint')!r}: a {ckpt.name} checkpoint has no "
                                 "skills; run policy_node alone")
        self.high, self.goals = high, ckpt.goals
        self.reload, self.path, self.run_id, self.model = bool(get("reload")), ckpt.path, get("run_id"), ckpt.digest
        self.version = self.path.stat().st_mtime_ns
        self.get_logger().info(f"p of {ckpt.path} ({ckpt.name}, epoch {ckpt.epoch}), skills "
                               f"{ckpt.kept or 'all'}, {'greedy' if get('greedy') else 'sampled'}, {get('device')}")

    def activate(self):
        self.skill_pub = self.hold(self.create_publisher(Skill, contract.SKILL, qos_profile(contract.SKILL)))
        self.term_pub = self.hold(self.create_publisher(Termination, contract.TERMINATION,
                                                        qos_profile(contract.TERMINATION)))
        self.observe_once_heard(self.skill_pub)  # by policy_node and a recorder
        self.log_until_an_episode(self.unheard)
        self.order.forget()

    def cleanup(self):
        self.high = self.goals = None  # the network goes with them

    def on_observation(self, msg: Observation):
        if self.run_id and msg.run_id != self.run_id:
            return self.order.ignore("foreign", "observation")  # another team's, on this namespace
        if not well_formed(msg):
            return self.order.ignore("malformed", "observation")
        if msg.terminated or msg.truncated:
            return  # the episode ends here: nothing to choose
        where = self.order.where(msg.episode_id, msg.step, msg.run_id)
        if where == NEW:
            if self.reload:
                self.refresh()
            self.order.begin(msg.episode_id, msg.run_id)
            self.high.reset(0, self.goals(msg.mission), msg.seed)
        elif where != CURRENT:
            if (where == STALE and self.last is not None and msg.run_id == self.order.run
                    and (msg.episode_id, msg.step) == (self.order.episode, self.order.step - 1)
                    and time.monotonic() - self.answered_at > 0.5):
                # the bridge sent its step again (it waits a second to): a policy node that joined late may
                # lack our answer too
                self.skill_pub.publish(self.last[0])
                self.term_pub.publish(self.last[1])
            elif where == UNSEEN and self.run_id and self.declined != (msg.run_id, msg.episode_id):
                self.declined = (msg.run_id, msg.episode_id)  # once: the bridge ends the episode on it
                out = Skill(episode_id=msg.episode_id, step=msg.step, run_id=msg.run_id, model=self.model,
                            cannot_join=True)
                out.stamp = self.get_clock().now().to_msg()
                self.skill_pub.publish(out)
            return self.order.ignore(where, "observation")
        choice = self.high.step(image_of(msg)[None], [msg.direction], [msg.last_action])
        beta, k = bool(choice.beta[0]), int(choice.k[0])
        beta_prob = float(choice.beta_prob[0])
        stamp = self.get_clock().now().to_msg()
        key = dict(stamp=stamp, episode_id=msg.episode_id, step=msg.step, run_id=msg.run_id)
        self.last = (Skill(**key, model=self.model, skill=k, beta=beta, skill_probs=choice.k_probs[0].tolist(), beta_prob=beta_prob),
                     Termination(**key, beta=beta, beta_prob=beta_prob))
        self.skill_pub.publish(self.last[0])
        self.term_pub.publish(self.last[1])
        self.get_logger().debug(f"episode {msg.episode_id} step {msg.step}: skill {k}, beta {int(beta)} "
                                f"(p(beta=1) {beta_prob:.3f})")
        self.order.answered()
        self.answered_at = time.monotonic()

    def refresh(self):
        """p's weights from the checkpoint file, if it changed since they were read."""
        from ..agent import load_high_level

        version = self.path.stat().st_mtime_ns
        if version == self.version:
            return
        try:
            self.model = load_high_level(self.path, self.high.p)
        except ValueError as exc:  # keep acting with what it has
            self.get_logger().warning(f"could not reload {self.path}: {exc}")
            return
        self.version, self.reloads = version, self.reloads + 1

    def finish(self):
        reloads = f"; {self.reloads} reloads of {self.path}" if self.reload else ""
        self.get_logger().info(self.order.summary() + reloads)


def main(args=None):
    node_main(SkillNode, args)


if __name__ == "__main__":
    main()
