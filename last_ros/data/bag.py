"""Bags: rosbag2-style folders holding one MCAP file of CDR messages. ROS-free.

Writing is data/writer.py's BagWriter. Reading: `read_trajectories` opens bags, files or folders of bags and yields
`Trajectory`s in recording order. A file that was never finished (no summary)
is streamed until it ends; in a finished file each chunk is read on its own,
so one corrupt chunk costs only the episodes that touch it. Either way the
complete episodes come back and a `DamagedBagWarning` names the file.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .. import contract
from ..segment.store import attach
from .schemas import SEPARATOR
from .trajectory import Provenance, Trajectory

OBSERVATION_TYPE = contract.TYPES[contract.OBSERVATION]
ACTION_TYPE = contract.TYPES[contract.ACTION]
SKILL_TYPE = contract.TYPES[contract.SKILL]
# Fields the reader needs; a bag whose schemas lack them is not ours.
REQUIRED_FIELDS = {
    OBSERVATION_TYPE: ("episode_id", "step", "level", "seed", "image", "direction", "mission",
                       "reward", "terminated", "truncated"),
    ACTION_TYPE: ("episode_id", "step", "action", "source", "subgoal"),
    SKILL_TYPE: ("episode_id", "step", "skill", "beta"),
}
KINDS = {OBSERVATION_TYPE: "obs", ACTION_TYPE: "act", SKILL_TYPE: "skill"}


class BagError(ValueError):
    """A bag that cannot be read at all; the message names the file."""


class ForeignBagError(BagError):
    """A bag whose schemas are not last_ros's."""


class DamagedBagWarning(UserWarning):
    """A truncated or corrupt bag: its complete episodes were read, the rest lost."""


# --------------------------------------------------------------------------- writing


# --------------------------------------------------------------------------- reading


def find_bags(paths: str | Path | Iterable[str | Path]) -> list[Path]:
    """MCAP files under `paths`: each an .mcap file, a bag folder or a folder of bags."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    found: list[Path] = []
    for p in map(Path, paths):
        if p.is_file():
            found.append(p)
        elif p.is_dir():
            files = sorted(p.rglob("*.mcap"))
            if not files:
                raise BagError(f"{p}: no .mcap file in this folder")
            found.extend(files)
        else:
            raise BagError(f"{p}: no such bag, file or folder")
    return found


@dataclass
class _Episode:
    namespace: str
    episode_id: int
    obs: dict = field(default_factory=dict)
    act: dict = field(default_factory=dict)
    skill: dict = field(default_factory=dict)  # skill_node's choices, where one ran
    last: int | None = None  # step of the terminal observation

    def complete(self) -> bool:
        """Ended, every observation, and every step's action: its message, or where that was lost (a node
        killed mid-step), the next observation's word on what the bridge executed."""
        return (self.last is not None and len(self.obs) == self.last + 1
                and all(s in self.act or getattr(self.obs[s + 1], "last_action", -1) >= 0 for s in range(self.last)))


def _fields(schema_text: str) -> set[str]:
    top = schema_text.split(SEPARATOR, 1)[0]
    names = set()
    for line in top.splitlines():
        parts = line.split("#", 1)[0].split()
        if len(parts) >= 2 and "=" not in parts[1]:
            names.add(parts[1])
    return names


class _BagFile:
    """Decodes one MCAP file into complete episodes.

    Episodes are assembled over the whole file and built at its end: messages
    of one step travel on separate topics, so a skill message may be stored
    after the observation that completed its episode.
    """

    def __init__(self, path: Path):
        from mcap_ros2.decoder import DecoderFactory

        self.path = path
        self.factory = DecoderFactory()
        self.schemas: dict = {}
        self.channels: dict = {}
        self.decoders: dict = {}  # channel id -> (kind, decode)
        self.open: dict[tuple[str, int], _Episode] = {}  # in order of first message
        self.damage: list[str] = []
        self.incomplete = 0

    # records -------------------------------------------------------------
    def add_schema(self, schema) -> None:
        self.schemas[schema.id] = schema

    def add_channel(self, channel) -> None:
        self.channels[channel.id] = channel
        schema = self.schemas.get(channel.schema_id)
        if schema is None or schema.name not in REQUIRED_FIELDS:
            return
        if schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
            raise ForeignBagError(f"{self.path}: channel {channel.topic} is {channel.message_encoding}/"
                                  f"{schema.encoding}, expected cdr/ros2msg")
        missing = [f for f in REQUIRED_FIELDS[schema.name] if f not in _fields(schema.data.decode())]
        if missing:
            raise ForeignBagError(f"{self.path}: schema {schema.name} of {channel.topic} lacks field(s) "
                                  f"{', '.join(missing)}: not a last_ros bag, or from an incompatible version")
        self.decoders[channel.id] = (KINDS[schema.name], self.factory.decoder_for("cdr", schema))

    def add_message(self, message) -> None:
        entry = self.decoders.get(message.channel_id)
        if entry is None:
            return
        kind, decode = entry
        msg = decode(message.data)
        namespace = self.channels[message.channel_id].topic.rsplit("/", 1)[0]
        key = (namespace, msg.episode_id)
        ep = self.open.get(key)
        if ep is None:
            ep = self.open[key] = _Episode(namespace, msg.episode_id)
        table = getattr(ep, kind)
        if kind == "act":  # every answer: the one executed is told by the next observation
            table.setdefault(msg.step, []).append(msg)
        else:
            table.setdefault(msg.step, msg)
        if kind == "obs" and (msg.terminated or msg.truncated):
            ep.last = msg.step
            table[msg.step] = msg  # a bridge that gave up on a step repeats it, ended: the end wins

    def finished(self) -> list[Trajectory]:
        """The complete episodes read so far, in recording order; the rest count as incomplete."""
        out = [self.trajectory(ep) for ep in self.open.values() if ep.complete()]
        self.incomplete += sum(1 for ep in self.open.values() if ep.obs and not ep.complete())
        self.open = {}
        return out

    def trajectory(self, ep: _Episode) -> Trajectory:
        T = ep.last
        obs = [ep.obs[s] for s in range(T + 1)]
        source = next((answers[0].source for answers in ep.act.values()), "")
        acts = [self.executed(ep.act.get(s, []), obs[s + 1], source) for s in range(T)]
        image = lambda o: np.frombuffer(bytes(o.image), np.uint8).reshape(contract.IMAGE_SHAPE)  # noqa: E731
        first, final = obs[0], obs[T]
        return Trajectory(
            goal=first.mission,
            images=np.stack([image(o) for o in obs[:T]]) if T else np.zeros((0, *contract.IMAGE_SHAPE), np.uint8),
            directions=np.array([o.direction for o in obs[:T]], np.uint8),
            actions=np.array([a.action for a in acts], np.int64),
            rewards=np.array([o.reward for o in obs[1:]], np.float32),
            subgoals=[a.subgoal for a in acts],
            terminated=bool(final.terminated),
            truncated=bool(final.truncated),
            provenance=Provenance(str(self.path), int(ep.episode_id), first.level, int(first.seed)),
            final_image=image(final),
            final_direction=int(final.direction),
            source=acts[0].source if acts else "",
            models=self.models(ep),
            **(self.skills(ep) if ep.skill else {}),
        )

    @staticmethod
    def executed(answers: list, after, source: str):
        """The answer the bridge executed: the observation after it states the action applied (bags of
        this version); an action for a step that was not the current one is ignored by the bridge but
        recorded all the same. Older bags: the first answer, which the bridge acts on."""
        applied = getattr(after, "last_action", -1)
        if applied >= 0:
            match = next((a for a in answers if a.action == applied), None)
            if match is None:  # the executed action's message is lost: keep what the environment did
                match = SimpleNamespace(action=applied, source=source, subgoal="")
            return match
        return answers[0]

    @staticmethod
    def models(ep: _Episode) -> tuple[str, ...]:
        """The checkpoints (Action.model, Skill.model) that answered the episode's steps; none in older bags."""
        answers = [m for s, ms in ep.act.items() if s < ep.last for m in ms]
        answers += [m for s, m in ep.skill.items() if s < ep.last]
        return tuple(sorted({getattr(m, "model", "") for m in answers} - {""}))

    @staticmethod
    def skills(ep: _Episode) -> dict:
        """skill_node's k_t and beta_t per step (-1 and False where a message is missing)."""
        got = [ep.skill.get(s) for s in range(ep.last)]
        return {"skills": np.array([m.skill if m else -1 for m in got], np.int64),
                "betas": np.array([bool(m.beta) if m else False for m in got], bool)}

    def check_ours(self) -> None:
        kinds = {kind for kind, _ in self.decoders.values()}
        if "obs" not in kinds:
            names = sorted({s.name for s in self.schemas.values()}) or ["none"]
            raise ForeignBagError(f"{self.path}: no {OBSERVATION_TYPE} channel (schemas: {', '.join(names)}): "
                                  "not a last_ros demonstration bag")

    # reading strategies -----------------------------------------------------
    def read(self) -> Iterator[Trajectory]:
        from mcap.exceptions import McapError
        from mcap.reader import SeekingReader

        with open(self.path, "rb") as f:
            try:
                summary = SeekingReader(f, validate_crcs=True).get_summary()
            except (McapError, ValueError, OSError, EOFError):
                summary = None  # unfinished or damaged at the end: stream it
            f.seek(0)
            if summary is not None and summary.chunk_indexes:
                self._read_chunks(f, summary)
            else:
                self._read_stream(f)
        yield from self.finished()

    def _handle(self, record) -> None:
        from mcap.records import Channel, Message, Schema

        if isinstance(record, Schema):
            self.add_schema(record)
        elif isinstance(record, Channel):
            self.add_channel(record)
        elif isinstance(record, Message):
            if not self.decoders:
                self.check_ours()
            self.add_message(record)

    def _read_stream(self, f) -> None:
        from mcap.stream_reader import StreamReader
        from mcap.writer import MCAP0_MAGIC

        try:
            for record in StreamReader(f, validate_crcs=True).records:
                self._handle(record)
        except ForeignBagError:
            raise
        except Exception as exc:  # a truncated tail or a corrupt record: keep what was read
            self.damage.append(f"unreadable from byte {f.tell()} on ({type(exc).__name__}: {exc})")
        if not self.decoders:
            f.seek(0)
            if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
                raise BagError(f"{self.path}: not an MCAP file ({'; '.join(self.damage) or 'empty'})")
            if self.schemas:
                self.check_ours()
            # else: cut off inside its first chunk, before any schema: nothing to recover

    def _read_chunks(self, f, summary) -> None:
        from mcap.stream_reader import StreamReader, breakup_chunk

        for schema in summary.schemas.values():
            self.add_schema(schema)
        for channel in summary.channels.values():
            self.add_channel(channel)
        self.check_ours()
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            try:
                f.seek(index.chunk_start_offset)
                chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
                records = breakup_chunk(chunk, validate_crc=True)
            except Exception as exc:
                self.damage.append(f"chunk at byte {index.chunk_start_offset} unreadable "
                                   f"({type(exc).__name__}: {exc})")
                continue
            for record in records:
                self._handle(record)


class BagTail:
    """A bag a recorder is still writing, read as it grows: each call decodes only the records appended
    since the last one and returns the episodes completed since (the recorder ends a chunk at each
    completed episode). For a learner taking episodes as they are recorded (rl/loop.py): reading the
    whole file at every look would cost more and more as it grows."""

    def __init__(self, path: str | Path):
        self.bag, self.offset = _BagFile(Path(path)), 0

    def new_episodes(self, skills: bool = False) -> list[Trajectory]:
        """Episodes completed since the last call, in recording order; with `skills`, only once skill_node's
        choice of every step is in too (the recorder waits for them as well)."""
        from mcap.records import Chunk
        from mcap.stream_reader import StreamReader, breakup_chunk
        from mcap.writer import MCAP0_MAGIC

        with open(self.bag.path, "rb") as f:
            if self.offset == 0:
                magic = f.read(len(MCAP0_MAGIC))
                if len(magic) < len(MCAP0_MAGIC):
                    return []
                if magic != MCAP0_MAGIC:
                    raise BagError(f"{self.bag.path}: not an MCAP file")
                self.offset = f.tell()
            f.seek(self.offset)
            records = StreamReader(f, skip_magic=True, emit_chunks=True).records
            while True:
                try:
                    record = next(records)
                    inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
                except StopIteration:  # the footer: the recorder has finished the file
                    break
                except Exception:  # a record still being written: read it at the next call
                    break
                for r in inner:
                    self.bag._handle(r)
                self.offset = f.tell()
        # A growing bag may yet get an episode's last action and skill messages: wait for them here.
        ready = [key for key, ep in self.bag.open.items()
                 if ep.complete() and all(s in ep.act and (not skills or s in ep.skill) for s in range(ep.last))]
        return [self.bag.trajectory(self.bag.open.pop(key)) for key in ready]


@dataclass
class ReadStats:
    """What reading found: complete episodes, partial ones dropped, damage seen."""

    files: int = 0
    episodes: int = 0
    incomplete: int = 0
    damaged: list[str] = field(default_factory=list)


def read_trajectories(paths, stats: ReadStats | None = None, segmentation: str | None = None
                      ) -> Iterator[Trajectory]:
    """Yield every complete episode of the bags under `paths`, file by file.

    Episodes that never ended (a seed the expert skipped, a recording cut off)
    are dropped and counted in `stats.incomplete`. A damaged file warns with
    `DamagedBagWarning`; a bag that is not ours raises `ForeignBagError`.
    With `segmentation`, each trajectory gets `beta_bar` and `g` from the
    segmentation of that name stored beside its bag (see last_ros.segment.store);
    segmentations made with different settings are refused, never mixed.
    """
    stats = stats if stats is not None else ReadStats()
    seen: dict = {}
    for path in find_bags(paths):
        bag = _BagFile(path)
        trajs = bag.read()
        if segmentation:
            trajs = list(trajs)
            attach(trajs, path, segmentation, seen)
        for traj in trajs:
            stats.episodes += 1
            yield traj
        stats.files += 1
        stats.incomplete += bag.incomplete
        if bag.damage:
            stats.damaged.append(str(path))
            warnings.warn(DamagedBagWarning(
                f"{path}: damaged bag, read its complete episodes only; {'; '.join(bag.damage)}; "
                f"{bag.incomplete} partial episode(s) dropped"), stacklevel=2)


def load_trajectories(paths, stats: ReadStats | None = None, segmentation: str | None = None) -> list[Trajectory]:
    return list(read_trajectories(paths, stats, segmentation))


__all__ = ["BagTail", "BagError", "ForeignBagError", "DamagedBagWarning", "ReadStats",
           "find_bags", "read_trajectories", "load_trajectories"]
