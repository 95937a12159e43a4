"""recorder: the contract topics into a rosbag2-style MCAP bag.

Subscribes to observation, action, skill, termination and mission (relative names, so a
namespace selects one bridge), stores each message's CDR bytes as received,
and ends the MCAP chunk at every completed episode, so completed episodes
survive a crash of this process. SIGINT or SIGTERM finishes the file.
"""

from __future__ import annotations

import os
import shutil
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path

from rclpy.serialization import deserialize_message

from last_ros_msgs.msg import Action, Mission, Observation, Skill

from .. import contract
from ..options import option
from ..data.writer import BagWriter
from .base import LastNode
from .parameters import ANY, ParameterError
from .qos import qos_profile
from .spin import main as node_main


LAYOUT = "foxglove_layout.json"  # written beside each bag: the eval layout with this bag's topic names


def foxglove_layout() -> str | None:
    """The text of the package's Foxglove layout: from its installed share folder, else the source tree."""
    candidates = [Path(__file__).resolve().parents[2] / "viewers" / "foxglove_eval_layout.json"]
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.insert(0, Path(get_package_share_directory("last_ros")) / "viewers" / "foxglove_eval_layout.json")
    except (ImportError, LookupError, ValueError):
        pass
    return next((c.read_text() for c in candidates if c.is_file()), None)


def fitted_layout(text: str, namespace: str, topics: set[str]) -> str:
    """The Foxglove layout `text` (its topics under /e0) for one bag: renamed to the bag's `namespace`, and
    without the paths to topics the bag holds no message of (BC's bag has no skill or termination, one
    recorded without render:=true no image), so that every topic a panel names is there to show."""
    import json

    layout = json.loads(text.replace('"/e0/', f'"{namespace}/').replace("(/e0/", f"({namespace}/"))
    for config in layout.get("configById", {}).values():
        image = config.get("imageMode", {})
        if "imageTopic" in image and image["imageTopic"] not in topics:
            del image["imageTopic"]
            config["foxglovePanelTitle"] = "the grid: no frames in this bag (recorded without render:=true)"
        if "paths" in config:
            config["paths"] = [p for p in config["paths"] if p["value"].split(".")[0] in topics]
        if "topicPath" in config and config["topicPath"].split(".")[0] not in topics:
            del config["topicPath"]
    return json.dumps(layout, indent=1) + "\n"


@dataclass
class RecorderParameters:
    bag: str = option("", "output folder, new or empty (empty: last_ros_bag_<date>_<time> here)")
    episodes: int = option(0, "stop after this many complete episodes; 0: until interrupted", bounds=ANY)
    compression: str = option("zstd", "chunk compression: zstd, lz4 or none")
    run_id: str = option("", "record only this run's messages (empty: the run of the first observation)")


class Recorder(LastNode):
    NAME = "recorder"
    PARAMETERS = RecorderParameters

    MAX_EARLY = 100_000  # held messages while no observation has come (a bridge that never starts)

    def setup(self):
        get = self.param
        folder = get("bag") or time.strftime("last_ros_bag_%Y%m%d_%H%M%S")
        self.target = get("episodes")
        compression = get("compression")
        if compression not in ("zstd", "lz4", "none"):
            raise ParameterError(f"parameter compression={compression!r}: expected zstd, lz4 or none")

        self.folder = Path(folder)
        if self.folder.exists() and (not self.folder.is_dir() or any(self.folder.iterdir())):
            raise ParameterError(f"parameter bag={folder!r}: bag folder {folder} exists and is not empty; "
                                 "never overwritten")
        ancestor = next(p for p in [self.folder, *self.folder.parents] if p.exists())
        if not (ancestor.is_dir() and os.access(ancestor, os.W_OK)):
            raise ParameterError(f"parameter bag={folder!r}: cannot create it ({ancestor} is not a writable folder)")
        names = {t: self.resolve_topic_name(t) for t in contract.TYPES}
        # The bag is made at the first message: a run that records nothing (a node that failed at
        # start-up) leaves no empty bag behind to block the rerun.
        self.bag: BagWriter | None = None
        self.make_bag = lambda: BagWriter(self.folder, {names[t]: contract.TYPES[t] for t in contract.TYPES},
                                          {names[t]: contract.qos(t) for t in contract.TYPES},
                                          compression="" if compression == "none" else compression)
        # episode id -> [terminal step or None, action steps, skill steps, steps whose action an observation told]
        self.pending: dict[int, list] = {}
        self.completed = 0
        self.run_id: str | None = get("run_id") or None  # None: the first observation's run, once it comes
        self.done_ids: set[int] = set()  # episodes recorded: a second one under the same id is refused
        self.refused = Counter()
        self.early: list[tuple] = []  # messages that came before the first observation named the run
        self.own_stamps: dict = {}  # the stamps of this run's latest observations (an ordered set)
        self.held_frames = deque(maxlen=8)  # frames whose observation has not come (yet)
        self.framed: dict = {}  # the stamps of the latest frames written (an ordered set)
        self.missions: set[int] = set()  # the episodes whose mission is recorded
        # the target reached: only the frames and missions still to come are taken (final_frame: the stamp of
        # the last observation's frame, where frames are published)
        self.closing, self.final_frame = False, None
        self.write_failed = False  # a write failed (a full disk): recording stopped, the bag left as flushed
        self.stored_topics: set[str] = set()  # what the bag holds messages of: what its layout may name
        for topic in contract.TYPES:
            self.create_subscription(self._type(topic), topic, self._callback(topic, names[topic]),
                                     qos_profile(topic), raw=True)
        self.get_logger().info(f"recording {', '.join(names.values())} to {self.folder}")

    @staticmethod
    def _type(topic):
        from sensor_msgs.msg import Image

        from last_ros_msgs.msg import Termination

        return {contract.OBSERVATION: Observation, contract.ACTION: Action, contract.SKILL: Skill,
                contract.TERMINATION: Termination, contract.MISSION: Mission, contract.IMAGE: Image}[topic]

    def _callback(self, topic, name):
        # Every contract message but the frames names its run; completion is judged by an episode's end,
        # every action, and every skill if it has any. A frame carries no run id, but the stamp of its
        # observation: kept once that observation is this run's.
        kind = self._type(topic)

        def store(data: bytes):
            if self.ended or (self.closing and topic not in (contract.IMAGE, contract.MISSION)):
                return
            try:
                handle(data)
            except OSError as exc:  # a full disk: what was flushed before stays readable
                self._cannot_write(exc)

        def _store_frame(data: bytes):
            stamp = deserialize_message(data, kind).header.stamp
            held = ((stamp.sec, stamp.nanosec), name, data, time.time_ns())
            if held[0] in self.own_stamps:
                self._write_frame(held)
            else:  # its observation is still in flight, or another run's: kept only if it comes soon
                self.held_frames.append(held)

        def _store_new(data: bytes):
            msg = deserialize_message(data, kind)
            if self.run_id is None and topic != contract.OBSERVATION:
                # The run is the first observation's, and topics are not ordered among themselves: an
                # action can arrive first (its observation resent late). Refused, it lost its episode.
                if len(self.early) < self.MAX_EARLY:
                    self.early.append((topic, name, kind, data, msg, time.time_ns()))
                else:
                    self.refused["a run without observations'"] += 1
                return
            self._store(topic, name, kind, data, msg, time.time_ns())
            if self.run_id is not None and self.early:
                early, self.early = self.early, []
                for held in early:
                    self._store(*held)
        handle = _store_frame if topic == contract.IMAGE else _store_new
        return store

    def _write(self, name, data, t_ns):
        if self.bag is None:
            self.bag = self.make_bag()
        self.bag.write(name, data, log_time_ns=t_ns)
        self.stored_topics.add(name)

    def _store(self, topic, name, kind, data, msg, t_ns):
        if self.ended or not self._ours(topic, msg):
            return
        self._write(name, data, t_ns)
        self.get_logger().debug(f"stored {topic} of episode {msg.episode_id}, step {getattr(msg, 'step', '-')}")
        if kind is Mission:
            self.missions.add(msg.episode_id)
            self._close_if_whole()
        if kind not in (Observation, Action, Skill):
            return
        entry = self.pending.setdefault(msg.episode_id, [None, set(), set(), set()])
        if kind is Observation:
            self._own_frame((msg.stamp.sec, msg.stamp.nanosec))
            if msg.step > 0 and msg.last_action >= 0:
                entry[3].add(msg.step - 1)  # the bridge's word on what it executed there
            if not (msg.terminated or msg.truncated):
                return
            entry[0] = msg.step
        else:
            entry[1 if kind is Action else 2].add(msg.step)
        if entry[0] is not None:
            self._check(msg.episode_id)

    def _own_frame(self, stamp) -> None:
        """This run's observation stamped `stamp`: its frame is this run's too (held, or still to come)."""
        self.own_stamps[stamp] = None
        if len(self.own_stamps) > 256:
            del self.own_stamps[next(iter(self.own_stamps))]
        for held in [h for h in self.held_frames if h[0] == stamp]:
            self.held_frames.remove(held)
            self._write_frame(held)

    def _write_frame(self, held) -> None:
        stamp = held[0]
        self._write(*held[1:])
        self.framed[stamp] = None
        if len(self.framed) > 256:
            del self.framed[next(iter(self.framed))]
        self._close_if_whole()

    def _ours(self, topic, msg) -> bool:
        """Only this run's messages, and no second episode under a recorded id."""
        if self.run_id is None and topic == contract.OBSERVATION:
            self.run_id = msg.run_id
            self.get_logger().info(f"recording run {msg.run_id or '(unnamed)'}")
        why = ("another run's" if msg.run_id != self.run_id else
               "a recorded episode's" if topic == contract.OBSERVATION and msg.episode_id in self.done_ids else
               "impossible steps'" if getattr(msg, "step", 0) > contract.MAX_STEP else "")
        if why:
            if not self.refused:
                self.get_logger().warning(f"refusing {why} messages on {topic} (run {msg.run_id!r}, episode "
                                          f"{msg.episode_id}): they are not this recording's")
            self.refused[why] += 1
        return not why

    def _check(self, episode_id):
        last, actions, skills, _ = self.pending[episode_id]
        if not all(s in actions for s in range(last)):
            return  # its final action is still in flight on the other topic
        if skills and not all(s in skills for s in range(last)):
            return  # driven by a skill node: its last choices are still in flight too
        # Older episodes still pending when a later one is whole will get no more messages. One that
        # ended and whose every executed action is known, if not by its message, lost its last messages
        # with a node killed mid-step (a reliable writer that dies cannot resend); the reader rebuilds
        # them from the observations, so it counts. The rest were abandoned (a skipped seed): forgotten.
        for old in sorted(e for e in self.pending if e < episode_id):
            o_last, o_actions, o_skills, told = self.pending.pop(old)
            lost = [s for s in range(o_last or 0) if s not in o_actions]
            if o_last is not None and all(s in told for s in lost):
                missing = [s for s in range(o_last) if o_skills and s not in o_skills]
                self.get_logger().warning(
                    f"episode {old}: no message came of " + " or ".join(
                        [f"its actions at steps {lost} (the bridge's observations say what it executed)"] * bool(lost)
                        + [f"its skill choices at steps {missing}"] * bool(missing))
                    + "; counted, as the reader will rebuild it")
                self._count(old, o_last)
        del self.pending[episode_id]
        self._count(episode_id, last)

    def _count(self, episode_id, last):
        self.done_ids.add(episode_id)
        self.bag.flush()
        self.completed += 1
        self.get_logger().info(f"recorded {self.completed}/{self.target or '-'} episodes "
                               f"(episode {episode_id}, {last} steps)")
        if self.target and self.completed >= self.target:
            # Topics are not ordered among themselves: the frame of the final observation comes after it, and an
            # episode's mission may come after its end. The recorder waits for them (at most a second, taking
            # nothing else), so the bag holds every mission and ends on the picture of how the episode ended.
            final = next(reversed(self.own_stamps), None)
            self.closing, self.final_frame = True, final if self.framed else None
            if not self._close_if_whole():
                self.create_timer(1.0, self._closed)

    def _awaited(self) -> list[str]:
        return ([f"mission of episode {e}" for e in sorted(self.done_ids - self.missions)]
                + ["final frame"] * (self.final_frame is not None and self.final_frame not in self.framed))

    def _close_if_whole(self) -> bool:
        """Closing, and nothing more to wait for: done (True)."""
        if self.closing and not self._awaited():
            self.end()
        return self.ended

    def _closed(self) -> None:
        if not self.ended:
            self.get_logger().warning(f"still missing 1 s after the last episode: {', '.join(self._awaited())}; "
                                      "the bag ends without it")
        self.end()

    def _cannot_write(self, exc: OSError) -> None:
        free = shutil.disk_usage(self.folder if self.folder.exists() else self.folder.parent).free / 2**20
        self.get_logger().error(f"{self.bag.path if self.bag else self.folder}: cannot write ({exc.strerror or exc}; "
                                f"{free:.0f} MiB free on its disk): recording stopped; at least the "
                                f"{self.completed} episode(s) flushed before stay readable")  # the failed write may
        # have landed its episode's chunk and failed after it: one more can read back
        self.write_failed = True
        self.end(failed=True)
        if self.bag is not None:
            self.bag.abandon()

    def finish(self):
        if self.write_failed:
            return
        try:
            self._finish()
        except OSError as exc:
            self._cannot_write(exc)

    def _write_layout(self) -> None:
        """viewers/foxglove_eval_layout.json beside the bag, fitted to it (fitted_layout), so the bag opens in
        Foxglove with every panel it names filled."""
        namespace = self.resolve_topic_name(contract.OBSERVATION).rsplit("/", 1)[0]
        text = foxglove_layout()
        if text is None:
            self.get_logger().warning("no viewers/foxglove_eval_layout.json found (package share or source tree): "
                                      "no layout written beside the bag")
            return
        (self.folder / LAYOUT).write_text(fitted_layout(text, namespace, self.stored_topics))

    def _finish(self):
        if self.early:  # no observation ever named the run: kept as they came, none is anyone's episode
            for topic, name, kind, data, msg, t_ns in self.early:
                self.bag = self.bag or self.make_bag()
                self.bag.write(name, data, log_time_ns=t_ns)
            self.get_logger().warning(f"{len(self.early)} messages came before any observation of their run; "
                                      "written, but they complete no episode")
            self.early = []
        if self.bag is None:
            self.get_logger().info(f"nothing recorded: no bag written to {self.folder}")
            return
        info = self.bag.close()
        self._write_layout()
        for episode_id, (last, actions, skills, _) in sorted(self.pending.items()):
            gaps = [] if last is None else [s for s in range(last) if s not in actions]
            missing = ("its end" if last is None else f"actions at steps {gaps}" if gaps else
                       f"skill choices at steps {[s for s in range(last) if s not in skills]}")
            self.get_logger().warning(f"episode {episode_id} incomplete, not counted: {len(actions)} actions, "
                                      f"waiting for {missing}")
        refused = "".join(f", {n} of {why} messages refused" for why, n in self.refused.items())
        self.get_logger().info(f"bag closed: {self.bag.folder} ({info['message_count']} messages, "
                               f"{self.completed} complete episodes{refused})")


def main(args=None):
    node_main(Recorder, args)


if __name__ == "__main__":
    main()
