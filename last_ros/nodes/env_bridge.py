"""env_bridge: one BabyAI environment on the ROS graph.

Publishes one Observation per step and steps when an Action arrives for the
current (episode, step); stale or duplicate actions are ignored and counted.
With `driver:=expert` the BabyAI bot drives: its actions go out on the action
topic exactly as a policy node's would, with its current subgoal, and a seed
on which the bot overruns its time budget is skipped and reported.

Parameters: level (a BabyAI-* id) or levels (a list, run in turn), episodes
(per level; 0 runs forever), seed (the first), seed_stride (distance between
this bridge's seeds, so bridges side by side never share one), driver
(expert | external), expert_budget_s, max_steps (0: the level's own),
wait_for_subscribers (subscribers each published topic must have before the
first reset), done_ends_episode, max_skips (consecutive skipped seeds before a level
is abandoned).
"""

from __future__ import annotations

import time

from rclpy.duration import Duration
from rclpy.node import Node
from std_msgs.msg import String

from last_ros_msgs.msg import Action, Observation

from .. import contract
from ..envs import DONE, Episode, Expert, ExpertFailure, ExpertTimeout, check_level
from ._common import ParameterError, qos_profile, run


class EnvBridge(Node):
    def __init__(self):
        super().__init__("env_bridge")
        p = {
            "level": "BabyAI-GoToLocal-v0", "levels": [""], "episodes": 1, "seed": 0, "seed_stride": 1,
            "driver": "external", "expert_budget_s": 5.0, "max_steps": 0, "wait_for_subscribers": 1,
            "done_ends_episode": False, "max_skips": 20,
        }
        for name, default in p.items():
            self.declare_parameter(name, default)
        get = lambda name: self.get_parameter(name).value  # noqa: E731
        levels = [lv for lv in (get("levels") or []) if lv] or [get("level")]
        self.levels = [check_level(lv) for lv in levels]
        self.episodes = get("episodes")
        self.seed0, self.stride = get("seed"), get("seed_stride")
        self.driver = get("driver")
        self.budget_s = float(get("expert_budget_s"))
        self.max_steps = get("max_steps")
        self.wait_for = get("wait_for_subscribers")
        self.done_ends = bool(get("done_ends_episode"))
        self.max_skips = get("max_skips")
        if self.driver not in ("expert", "external"):
            raise ParameterError(f"parameter driver={self.driver!r}: expected 'expert' or 'external'")
        for name in ("episodes", "seed", "wait_for_subscribers", "max_steps"):
            if get(name) < 0:
                raise ParameterError(f"parameter {name}={get(name)}: must be >= 0")
        if self.stride < 1 or self.max_skips < 1 or self.budget_s <= 0:
            raise ParameterError("parameters seed_stride and max_skips must be >= 1, expert_budget_s > 0")

        self.obs_pub = self.create_publisher(Observation, contract.OBSERVATION, qos_profile(contract.OBSERVATION))
        self.mission_pub = self.create_publisher(String, contract.MISSION, qos_profile(contract.MISSION))
        if self.driver == "expert":
            self.action_pub = self.create_publisher(Action, contract.ACTION, qos_profile(contract.ACTION))
        else:
            self.create_subscription(Action, contract.ACTION, self.on_action, qos_profile(contract.ACTION))

        self.done, self.status = False, 0
        self.level_index, self.level_episodes, self.seed_index, self.skips = 0, 0, 0, 0
        self.episode_id = -1
        self.env: Episode | None = None
        self.expert: Expert | None = None
        self.active = False
        self.stats = {"episodes": 0, "steps": 0, "successes": 0, "skipped": 0, "ignored_actions": 0}
        self.skipped: list[str] = []
        self.t_start = None
        # Wait for the recorder / policy to be matched before the first reset,
        # so no observation is published into the void.
        self.timer = self.create_timer(0.01, self.tick)
        self.get_logger().info(f"{self.driver} driver, levels {', '.join(self.levels)}, "
                               f"{self.episodes or 'unlimited'} episode(s) each, seeds {self.seed0}+{self.stride}k")

    # -- the loop -----------------------------------------------------------
    def tick(self):
        if self.t_start is None:
            # Every topic we publish must be matched, or its first messages are lost.
            pubs = [self.obs_pub] + ([self.action_pub] if self.driver == "expert" else [])
            if any(pub.get_subscription_count() < self.wait_for for pub in pubs):
                return
            self.t_start = time.perf_counter()
            self.timer.cancel()
            self.timer = self.create_timer(0.0, self.tick)  # from now on: as fast as the loop goes
        if self.active:
            if self.driver == "expert":
                self.run_expert_episode()
            return
        self.begin_episode()

    def begin_episode(self):
        if self.episodes and self.level_episodes >= self.episodes:
            self.next_level()
        if self.level_index >= len(self.levels):
            return self.finish_run()
        level = self.levels[self.level_index]
        if self.env is None or self.env.level != level:
            if self.env is not None:
                self.env.close()
            self.env = Episode(level, self.max_steps or None)
            self.expert = Expert(self.env, self.budget_s) if self.driver == "expert" else None
        seed = self.seed0 + self.stride * self.seed_index
        self.seed_index += 1
        self.episode_id += 1
        first = self.env.reset(seed)
        if self.expert is not None:
            try:
                self.expert.start()
            except (ExpertTimeout, ExpertFailure) as exc:
                return self.skip(exc, 0)
        self.mission_pub.publish(String(data=first.mission))
        self.publish(first)
        self.active = True

    def run_expert_episode(self):
        """One whole expert episode per callback: the bot, the action, the step."""
        while self.active:
            try:
                action, subgoal = self.expert.act()
            except (ExpertTimeout, ExpertFailure) as exc:
                return self.skip(exc, self.env.last.step)
            msg = Action(episode_id=self.episode_id, step=self.env.last.step, action=action,
                         source="expert", subgoal=subgoal)
            msg.stamp = self.get_clock().now().to_msg()
            self.action_pub.publish(msg)
            self.apply(action)

    def on_action(self, msg: Action):
        if not self.active or msg.episode_id != self.episode_id or msg.step != self.env.last.step:
            self.stats["ignored_actions"] += 1
            return
        self.apply(msg.action)

    def apply(self, action: int):
        step = self.env.step(action)
        if action == DONE and self.done_ends and not step.done:
            step.terminated = True  # the agent declared the task done: it ends, unrewarded
        self.stats["steps"] += 1
        self.publish(step)
        if step.done:
            self.end_episode(step)

    def publish(self, step):
        env = self.env
        msg = Observation(episode_id=self.episode_id, step=step.step, level=env.level, seed=env.seed,
                          image=step.image.reshape(-1), direction=step.direction, mission=step.mission,
                          reward=step.reward, terminated=step.terminated, truncated=step.truncated)
        msg.stamp = self.get_clock().now().to_msg()
        self.obs_pub.publish(msg)

    def end_episode(self, step):
        self.active = False
        self.level_episodes += 1
        self.skips = 0
        self.stats["episodes"] += 1
        self.stats["successes"] += int(step.terminated and step.reward > 0)

    def skip(self, exc, step: int):
        self.active = False
        why = "overran its time budget" if isinstance(exc, ExpertTimeout) else f"failed ({exc})"
        where = f"{self.env.level} seed {self.env.seed}"
        self.get_logger().warning(f"skipped seed: {where}: the expert {why} at step {step} "
                                  f"(episode {self.episode_id} left unfinished)")
        self.stats["skipped"] += 1
        self.skipped.append(where)
        self.skips += 1
        if self.skips >= self.max_skips:
            self.get_logger().error(f"abandoned level {self.env.level}: {self.skips} seeds skipped in a row")
            self.next_level()
            self.status = 1

    def next_level(self):
        self.level_index, self.level_episodes, self.seed_index, self.skips = self.level_index + 1, 0, 0, 0

    def finish_run(self):
        s = self.stats
        dt = time.perf_counter() - (self.t_start or time.perf_counter())
        self.get_logger().info(
            f"finished: {s['episodes']} episodes, {s['steps']} steps in {dt:.1f} s "
            f"({s['steps'] / max(dt, 1e-9):.0f} steps/s), {s['successes']} successes, "
            f"{s['skipped']} seeds skipped, {s['ignored_actions']} stale or duplicate actions ignored")
        # Reliable delivery of the last episode before the process (and its DDS writer) goes.
        for pub in (self.obs_pub, self.mission_pub, getattr(self, "action_pub", None)):
            if pub is not None and pub.get_subscription_count() > 0:
                pub.wait_for_all_acked(Duration(seconds=10))
        self.done = True

    def finish(self):
        if self.env is not None:
            self.env.close()


def main(args=None):
    raise SystemExit(run(EnvBridge, args))


if __name__ == "__main__":
    main()
