"""recorder: the contract topics into a rosbag2-style MCAP bag.

Subscribes to observation, action, skill and mission (relative names, so a
namespace selects one bridge), stores each message's CDR bytes as received,
and ends the MCAP chunk at every completed episode, so completed episodes
survive a crash of this process. SIGINT or SIGTERM finishes the file.

Parameters: bag (output folder, must not exist or be empty), episodes (stop
after this many complete episodes; 0: until interrupted), compression
(zstd | lz4 | none).
"""

from __future__ import annotations

import time

from rclpy.node import Node
from rclpy.serialization import deserialize_message

from last_ros_msgs.msg import Action, Observation

from .. import contract
from ..data.bag import BagWriter
from ._common import ParameterError, qos_profile, run


class Recorder(Node):
    def __init__(self):
        super().__init__("recorder")
        self.declare_parameter("bag", "")
        self.declare_parameter("episodes", 0)
        self.declare_parameter("compression", "zstd")
        folder = self.get_parameter("bag").value or time.strftime("last_ros_bag_%Y%m%d_%H%M%S")
        self.target = self.get_parameter("episodes").value
        compression = self.get_parameter("compression").value
        if self.target < 0:
            raise ParameterError(f"parameter episodes={self.target}: must be >= 0")
        if compression not in ("zstd", "lz4", "none"):
            raise ParameterError(f"parameter compression={compression!r}: expected zstd, lz4 or none")

        self.done, self.status = False, 0
        names = {t: self.resolve_topic_name(t) for t in contract.TYPES}
        try:
            self.bag = BagWriter(folder, {names[t]: contract.TYPES[t] for t in contract.TYPES},
                                 {names[t]: contract.qos(t) for t in contract.TYPES},
                                 compression="" if compression == "none" else compression)
        except (FileExistsError, FileNotFoundError) as exc:
            raise ParameterError(f"parameter bag={folder!r}: {exc}") from exc
        self.pending: dict[int, list] = {}  # episode id -> [terminal step or None, action steps]
        self.completed = 0
        for topic in contract.TYPES:
            self.create_subscription(self._type(topic), topic, self._callback(topic, names[topic]),
                                     qos_profile(topic), raw=True)
        self.get_logger().info(f"recording {', '.join(names.values())} to {self.bag.folder}")

    @staticmethod
    def _type(topic):
        if topic == contract.MISSION:
            from std_msgs.msg import String
            return String
        if topic == contract.SKILL:
            from last_ros_msgs.msg import Skill
            return Skill
        return {contract.OBSERVATION: Observation, contract.ACTION: Action}[topic]

    def _callback(self, topic, name):
        def store(data: bytes):
            if self.done:
                return
            self.bag.write(name, data)
            if topic == contract.OBSERVATION:
                msg = deserialize_message(data, Observation)
                entry = self.pending.setdefault(msg.episode_id, [None, set()])
                if msg.terminated or msg.truncated:
                    entry[0] = msg.step
                    self._check(msg.episode_id)
            elif topic == contract.ACTION:
                msg = deserialize_message(data, Action)
                entry = self.pending.setdefault(msg.episode_id, [None, set()])
                entry[1].add(msg.step)
                if entry[0] is not None:
                    self._check(msg.episode_id)
        return store

    def _check(self, episode_id):
        last, actions = self.pending[episode_id]
        if len(actions) < last or not all(s in actions for s in range(last)):
            return  # its final action is still in flight on the other topic
        del self.pending[episode_id]
        # Older episodes still pending were abandoned (a skipped seed): forget them.
        for old in [e for e in self.pending if e < episode_id]:
            del self.pending[old]
        self.bag.flush()
        self.completed += 1
        self.get_logger().info(f"recorded {self.completed}/{self.target or '-'} episodes "
                               f"(episode {episode_id}, {last} steps)")
        if self.target and self.completed >= self.target:
            self.done = True

    def finish(self):
        info = self.bag.close()
        self.get_logger().info(f"bag closed: {self.bag.folder} ({info['message_count']} messages, "
                               f"{self.completed} complete episodes)")


def main(args=None):
    raise SystemExit(run(Recorder, args))


if __name__ == "__main__":
    main()
