"""env_bridge: one BabyAI environment on the ROS graph.

Publishes one Observation per step (with the action it applied to get there)
and steps when an Action arrives for the current (episode, step); stale or
duplicate actions are ignored and counted. With `driver:=expert` the BabyAI
bot drives: its actions go out on the action topic exactly as a policy node's
would, with its current subgoal, and a seed on which the bot overruns its planning
budget (counted in its own work, so the same on any machine) is skipped and reported. With `driver:=policy` a policy node drives: the
bridge waits until an action publisher and `wait_for_subscribers` observation
subscribers (skill node, policy node, recorder) are matched, and an episode
whose action does not come within `action_timeout_s` ends there as truncated
(its last observation is published again, truncated) and the next one starts.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass

from rclpy.duration import Duration

from last_ros_msgs.msg import Action, Mission, Observation

from .. import contract
from ..options import option
from ..data.account import Account
from ..envs import DONE, PLANNING_BUDGET, Episode, Expert, ExpertError, ExpertOverBudget, ExpertStalled, check_level
from .base import LastNode
from .parameters import ANY, ONE_OR_LIST, POSITIVE, ParameterError, one_or_list
from .qos import qos_profile
from .spin import main as node_main


RESEND_S = 1.0  # driver:=policy: an observation unanswered this long is sent again (once per RESEND_S)


@dataclass
class BridgeParameters:
    levels: str | list = option("BabyAI-GoToLocal-v0", "a BabyAI level id, or a list of them played in turn",
                                bounds=ONE_OR_LIST)
    episodes: int | list = option(1, "episodes per level, or a list of counts, one per level; 0 runs forever",
                                  bounds=ONE_OR_LIST)
    seed: int | list = option(0, "first seed of every level, or a list of first seeds, one per level",
                              bounds=ONE_OR_LIST)
    seed_stride: int = option(1, "distance between this bridge's seeds, so bridges side by side never share one",
                              bounds=POSITIVE)
    driver: str = option("external", "expert (the BabyAI bot), policy (a policy node) or external (anything)")
    expert_budget: int = option(PLANNING_BUDGET, "grid cells the bot's searches may expand per episode (its own "
                                "work, not seconds); a seed that overruns it is skipped", bounds=POSITIVE)
    action_timeout_s: float = option(30.0, "driver:=policy: an episode whose action does not come in this time ends "
                                     "truncated", bounds=(0.001, float("inf")))
    policy_wait_s: float = option(120.0, "driver:=policy: how long to wait for a policy to answer again before the "
                                  "next episode; then the run ends, failed", bounds=(0.001, float("inf")))
    max_steps: int = option(0, "step limit per episode; 0: the level's own", bounds=(0, contract.MAX_STEP))
    wait_for_subscribers: int = option(1, "observation subscribers to wait for before the first reset", bounds=ANY)
    done_ends_episode: bool = option(False, "the done action ends the episode (unrewarded)")
    max_skips: int = option(20, "consecutive skipped seeds before a level is abandoned", bounds=POSITIVE)
    run_id: str = option("", "this run's id, stamped on every observation (empty: a new random one); only actions "
                         "that carry it are taken")
    account: str = option("", "a file for the bridge's own account of every episode it ends (one JSON line each: "
                          "actions, outcome, a digest of its observations), against which a recording is checked "
                          "(data/account.py); empty: none")
    credit_file: str = option("", "driver:=policy: a file holding how many episodes this bridge may begin, a count "
                              "its writer only raises (online RL's learner paces its teams with it, so that no "
                              "episode is played only to be passed over); empty: no limit")
    render: bool = option(False, "publish each step's frame on image (sensor_msgs/Image rgb8: the whole grid, the "
                          "agent's view highlighted, as minigrid renders it), stamped as its observation")


class EnvBridge(LastNode):
    NAME = "env_bridge"
    PARAMETERS = BridgeParameters
    TILE = 16  # pixels per grid cell of the rendered frame
    # The frame of the rendered image: the level's whole grid seen from above, cell (0, 0) (minigrid's x
    # right, y down) at the image's top-left corner, TILE pixels per cell; no transform links it to others.
    FRAME = "babyai_grid"

    def setup(self):
        get = self.param
        self.levels = [check_level(lv) for lv in one_or_list(get("levels"), str, "levels")]
        self.stride = get("seed_stride")
        self.driver = get("driver")
        self.budget = get("expert_budget")
        self.timeout_s = float(get("action_timeout_s"))
        self.policy_wait_s = float(get("policy_wait_s"))
        self.max_steps = get("max_steps")
        self.wait_for = get("wait_for_subscribers")
        self.done_ends = bool(get("done_ends_episode"))
        self.max_skips = get("max_skips")
        self.run_id = get("run_id") or uuid.uuid4().hex[:12]
        self.render = bool(get("render"))
        self.credit_file = get("credit_file")
        if self.credit_file and self.driver != "policy":
            raise ParameterError(f"parameter credit_file={self.credit_file!r}: only driver:=policy is paced")
        self.waiting_credit = False  # an episode is due and the credit file allows no more yet
        try:
            self.account = Account(get("account")) if get("account") else None
        except OSError as exc:
            raise ParameterError(f"parameter account={get('account')!r}: cannot write it "
                                 f"({exc.strerror or exc})") from None
        if self.driver not in ("expert", "policy", "external"):
            raise ParameterError(f"parameter driver={self.driver!r}: expected 'expert', 'policy' or 'external'")
        self.first_seeds = self._per_level("seed", "first seed")
        self.counts = counts = self._per_level("episodes", "count")  # 0: that level runs forever
        self.episodes = sum(counts) if all(counts) else 0  # the run's total, 0 if it has none

        self.obs_pub = self.create_publisher(Observation, contract.OBSERVATION, qos_profile(contract.OBSERVATION))
        self.mission_pub = self.create_publisher(Mission, contract.MISSION, qos_profile(contract.MISSION))
        if self.render:
            from sensor_msgs.msg import Image

            self.Image = Image
            self.image_pub = self.create_publisher(Image, contract.IMAGE, qos_profile(contract.IMAGE))
        if self.driver == "expert":
            self.action_pub = self.create_publisher(Action, contract.ACTION, qos_profile(contract.ACTION))
        else:
            self.action_sub = self.create_subscription(Action, contract.ACTION, self.on_action,
                                                       qos_profile(contract.ACTION))

        self.level_index, self.level_episodes, self.seed_index, self.skips = 0, 0, 0, 0
        self.episode_id = -1
        self.env: Episode | None = None
        self.expert: Expert | None = None
        self.active = False
        self.paused = False  # driver:=policy: an episode waits for a policy to answer it
        self.last_action = -1
        self.waiting_since = 0.0  # when the current observation went out (driver:=policy's timeout)
        self.resends = 0  # times the current observation was sent again
        self.stats = {"episodes": 0, "steps": 0, "successes": 0, "skipped": 0, "ignored_actions": 0, "timeouts": 0,
                      "foreign_actions": 0, "malformed_actions": 0, "resent": 0, "declined": 0}
        self.skipped: list[str] = []
        self.t_start = None
        self.log_while_waiting(lambda: self.waiting_for() if self.t_start is None else "")
        # Wait for the recorder / policy to be matched before the first reset,
        # so no observation is published into the void.
        self.timer = self.create_timer(0.01, self.tick)
        seeds = ", ".join(f"{s}+{self.stride}k" for s in dict.fromkeys(self.first_seeds))
        each = (f"{self.counts[0] or 'unlimited'} episode(s) each" if len(set(self.counts)) == 1 else
                f"{', '.join(map(str, self.counts))} episode(s)")
        self.get_logger().info(f"run {self.run_id}: {self.driver} driver, levels {', '.join(self.levels)}, {each}, "
                               f"seeds {seeds}")

    def _per_level(self, name: str, what: str) -> list[int]:
        """A ONE_OR_LIST int parameter as one value per level (one given: the same for all), each >= 0."""
        values = one_or_list(self.param(name), int, name)
        if any(v < 0 for v in values):
            raise ParameterError(f"parameter {name}={self.param(name)}: must be >= 0")
        if len(values) == 1:
            values *= len(self.levels)
        if len(values) != len(self.levels):
            raise ParameterError(f"parameter {name}={values}: one {what} per level ({len(self.levels)}), or one "
                                 "for all")
        return values

    # -- the loop -----------------------------------------------------------
    def ready(self) -> bool:
        """Every topic we publish is matched (or its first messages are lost), and a policy can answer."""
        pubs = [self.obs_pub] + ([self.action_pub] if self.driver == "expert" else [])
        if any(pub.get_subscription_count() < self.wait_for for pub in pubs):
            return False
        return self.driver != "policy" or self.action_sub.get_publisher_count() > 0

    def waiting_for(self) -> str:
        pubs = [("observation", self.obs_pub)] + ([("action", self.action_pub)] if self.driver == "expert" else [])
        want = [f"{self.wait_for} subscriber(s) of {self.resolve_topic_name(topic)} ({pub.get_subscription_count()} so "
                f"far)" for topic, pub in pubs if pub.get_subscription_count() < self.wait_for]
        if self.driver == "policy" and self.action_sub.get_publisher_count() == 0:
            want.append(f"a publisher of {self.resolve_topic_name(contract.ACTION)} (a policy node)")
        return " and ".join(want)

    def tick(self):
        if self.t_start is None:
            if not self.ready():
                return
            self.t_start = time.perf_counter()
            self.timer.cancel()
            if self.driver == "expert":
                self.timer = self.create_timer(0.0, self.tick)  # from now on: as fast as the bot goes
            elif self.driver == "policy":  # the action timeout, and resuming after a pause
                # (paced, it also looks for credit: a round of the learner waits on the first episodes' start)
                self.timer = self.create_timer(min(0.02 if self.credit_file else 0.1, self.timeout_s / 4),
                                               self.check_timeout)
            self.begin_episode()
            return
        if self.active and self.driver == "expert":
            self.run_expert_episode()
        elif not self.active:
            self.begin_episode()

    def begin_episode(self):
        if self.level_index < len(self.levels) and 0 < self.counts[self.level_index] <= self.level_episodes:
            self.next_level()
        if self.level_index >= len(self.levels):
            return self.finish_run()
        if self.driver == "policy" and not self.ready():
            if not self.paused:
                self.get_logger().warning(f"no policy to answer: waiting up to {self.policy_wait_s:g} s for one "
                                          "before the next episode")
                self.paused, self.paused_since = True, time.monotonic()  # check_timeout() goes on once one is there
            elif time.monotonic() - self.paused_since > self.policy_wait_s:
                self.get_logger().error(f"no policy answered for {self.policy_wait_s:g} s: ending the run after "
                                        f"{self.stats['episodes']} episodes")
                self.fail()
                self.finish_run()
            return
        self.paused = False
        if self.credit_file and self.episode_id + 1 >= self.credit():
            if not self.waiting_credit:
                self.get_logger().debug(f"{self.episode_id + 1} episodes begun, as many as {self.credit_file} "
                                        "allows: waiting for more")
            self.waiting_credit = True  # check_timeout() asks again
            return
        self.waiting_credit = False
        level = self.levels[self.level_index]
        if self.env is None or self.env.level != level:
            if self.env is not None:
                self.env.close()
            self.env = Episode(level, self.max_steps or None)
            self.expert = Expert(self.env, self.budget) if self.driver == "expert" else None
        seed = self.first_seeds[self.level_index] + self.stride * self.seed_index
        self.seed_index += 1
        self.episode_id += 1
        self.last_action = -1
        first = self.env.reset(seed)
        if self.account is not None:
            self.account.begin(self.episode_id, self.env.level, seed)
            self.account.step(first.image, first.direction)
        if self.expert is not None:
            try:
                self.expert.start()
            except ExpertError as exc:
                return self.skip(exc, 0)
        mission = Mission(episode_id=self.episode_id, run_id=self.run_id, level=self.env.level, seed=seed,
                          mission=first.mission)
        mission.stamp = self.get_clock().now().to_msg()
        self.mission_pub.publish(mission)
        self.active = True
        self.publish(first)

    def run_expert_episode(self):
        """One whole expert episode per callback: the bot, the action, the step."""
        while self.active:
            try:
                action, subgoal = self.expert.act()
            except ExpertError as exc:
                return self.skip(exc, self.env.last.step)
            msg = Action(episode_id=self.episode_id, step=self.env.last.step, run_id=self.run_id, action=action,
                         source="expert", subgoal=subgoal)
            msg.stamp = self.get_clock().now().to_msg()
            self.action_pub.publish(msg)
            self.apply(action)

    def on_action(self, msg: Action):
        if msg.run_id != self.run_id:  # another run's, sharing this graph and namespace
            self.stats["foreign_actions"] += 1
            return
        if not 0 <= msg.action < contract.NUM_ACTIONS:
            self.stats["malformed_actions"] += 1  # a damaged or forged message, never a crash
            return
        if not self.active or msg.episode_id != self.episode_id or msg.step != self.env.last.step:
            self.stats["ignored_actions"] += 1
            return
        if msg.source == contract.CANNOT_JOIN:  # a model node restarted in this episode's middle
            self.stats["declined"] += 1
            return self.truncate("a model node that did not see it begin cannot play it (restarted?)")
        self.apply(msg.action)
        if not self.active and not self.ended:
            self.begin_episode()  # a driven bridge goes on at once, not on a timer

    def apply(self, action: int):
        step = self.env.step(action)
        self.last_action = int(action)
        if self.account is not None:
            self.account.step(step.image, step.direction, action)
        if action == DONE and self.done_ends and not step.done:
            step.terminated = True  # the agent declared the task done: it ends, unrewarded
        self.stats["steps"] += 1
        self.get_logger().debug(f"episode {self.episode_id} step {step.step - 1}: applied action {action}"
                                + (f", ended (reward {step.reward:.3f})" if step.done else ""))
        if step.done:
            self.end_episode(step)
        self.publish(step)

    def credit(self) -> int:
        """The episodes the credit file allows in all (0 while it is missing or not yet a count: its writer
        replaces it whole, so a partial count is never read)."""
        try:
            with open(self.credit_file) as f:
                return int(f.read().strip() or 0)
        except (OSError, ValueError):
            return 0

    def check_timeout(self):
        if self.paused or self.waiting_credit:
            return self.begin_episode()
        if not self.active:
            return
        waited = time.monotonic() - self.waiting_since
        if waited < self.timeout_s:
            if waited >= RESEND_S * (self.resends + 1):
                # Sent again (the timeout still runs from the first): a node that subscribed after it went out
                # (the subscriber count can be met by another team's nodes in a shared namespace) takes it up;
                # one that had it counts a duplicate.
                self.resends += 1
                self.stats["resent"] += 1
                self.publish(self.env.last, again=True)
            return
        self.stats["timeouts"] += 1
        self.truncate(f"no action within {self.timeout_s:g} s")

    def truncate(self, why: str):
        step = self.env.last
        self.get_logger().warning(f"episode {self.episode_id} ({self.env.level} seed {self.env.seed}) truncated at "
                                  f"step {step.step}: {why}")
        step.truncated = True
        self.end_episode(step)
        self.publish(step)  # the same step again, now ended: recorder and nodes close the episode
        self.begin_episode()

    def publish(self, step, again: bool = False):
        env = self.env
        msg = Observation(episode_id=self.episode_id, step=step.step, run_id=self.run_id, level=env.level, seed=env.seed,
                          image=step.image.reshape(-1), direction=step.direction, last_action=self.last_action,
                          mission=step.mission, reward=step.reward, terminated=step.terminated,
                          truncated=step.truncated)
        msg.stamp = self.get_clock().now().to_msg()
        if not again:
            self.waiting_since, self.resends = time.monotonic(), 0
        self.obs_pub.publish(msg)
        if self.render and not again:  # after its observation, which a recorder needs first to keep it
            self.publish_frame(msg.stamp)

    def publish_frame(self, stamp):
        frame = self.env.frame(self.TILE)
        image = self.Image(height=frame.shape[0], width=frame.shape[1], encoding="rgb8", step=frame.shape[1] * 3,
                           data=frame.tobytes())
        image.header.stamp = stamp  # viewers line it up with the observation, skill and action of its step
        image.header.frame_id = self.FRAME
        self.image_pub.publish(image)

    def end_episode(self, step):
        self.active = False
        self.level_episodes += 1
        self.skips = 0
        self.stats["episodes"] += 1
        self.stats["successes"] += int(step.terminated and step.reward > 0)
        if self.account is not None:
            self.account.end(step.reward, step.terminated, step.truncated)

    def skip(self, exc, step: int):
        self.active = False
        why = {ExpertOverBudget: f"overran its planning budget ({exc})",
               ExpertStalled: f"stalled past the {self.expert.watchdog_s:g} s watchdog (a skip that depends on the "
                              "machine's load)"}.get(type(exc), f"failed ({exc})")
        where = f"{self.env.level} seed {self.env.seed}"
        self.get_logger().warning(f"skipped seed: {where}: the expert {why} at step {step} "
                                  f"(episode {self.episode_id} left unfinished)")
        self.stats["skipped"] += 1
        self.skipped.append(where)
        self.skips += 1
        if self.skips >= self.max_skips:
            self.get_logger().error(f"abandoned level {self.env.level}: {self.skips} seeds skipped in a row")
            self.next_level()
            self.fail()

    def next_level(self):
        self.level_index, self.level_episodes, self.seed_index, self.skips = self.level_index + 1, 0, 0, 0

    def summary(self) -> str:
        s = self.stats
        dt = time.perf_counter() - (self.t_start or time.perf_counter())
        timeouts = f", {s['timeouts']} truncated for want of an action" if self.driver == "policy" else ""
        timeouts += f", {s['foreign_actions']} actions of other runs ignored" if s["foreign_actions"] else ""
        timeouts += f", {s['malformed_actions']} malformed actions ignored" if s["malformed_actions"] else ""
        timeouts += f", {s['resent']} observations sent again" if s["resent"] else ""
        timeouts += f", {s['declined']} ended by a model node that could not join them" if s["declined"] else ""
        return (f"{s['episodes']} episodes, {s['steps']} steps in {dt:.1f} s "
                f"({s['steps'] / max(dt, 1e-9):.0f} steps/s), {s['successes']} successes, "
                f"{s['skipped']} seeds skipped, {s['ignored_actions']} stale or duplicate actions ignored{timeouts}")

    def finish_run(self):
        self.get_logger().info(f"finished: {self.summary()}")
        self.deliver(10)
        self.end()
        self.timer.cancel()

    def deliver(self, seconds: float):
        """Reliable delivery of what was published (the last episode) before the process and its DDS writers
        go."""
        for pub in (self.obs_pub, self.mission_pub, getattr(self, "action_pub", None)):
            if pub is not None and pub.get_subscription_count() > 0:
                pub.wait_for_all_acked(Duration(seconds=seconds))

    def finish(self):
        if not self.ended:  # stopped by a signal before its episodes were played
            self.deliver(1)  # the episodes it did finish reach the recorder
            target = f" of {self.episodes}" if self.episodes else ""
            log = self.get_logger().warning if self.episodes else self.get_logger().info
            if self.t_start is None:
                log(f"interrupted before the first episode, waiting for {self.waiting_for()}")
            else:
                where = f", episode {self.episode_id} left unfinished at step {self.env.last.step}" if self.active \
                    else ""
                log(f"interrupted after {self.stats['episodes']}{target} episodes{where}: {self.summary()}")
            if self.episodes:  # a run asked for a number of episodes and did not play them all
                self.fail()
        if self.env is not None:
            self.env.close()
        if self.account is not None:
            self.account.close()


def main(args=None):
    node_main(EnvBridge, args)


if __name__ == "__main__":
    main()
