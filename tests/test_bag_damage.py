"""Truncated, corrupt, crashed and foreign bags: complete episodes come back,
a warning or error names the file, nothing already recorded is lost."""

import os
import re
import signal

import pytest

from conftest import LEVELS, SEED, wait_for
from last_ros.data import BagError, DamagedBagWarning, ForeignBagError, ReadStats, load_trajectories


def _mcap(folder):
    (path,) = folder.glob("*.mcap")
    return path


def _chunks(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _same(a, b):
    return a.provenance.seed == b.provenance.seed and a.provenance.level == b.provenance.level and \
        a.actions.tolist() == b.actions.tolist()


@pytest.mark.parametrize("cut_in_chunk", [0, 2, -1])
def test_truncated_bag_yields_its_complete_episodes_and_warns(recorded, bag_copy, cut_in_chunk):
    full = load_trajectories(recorded[0])
    path = _mcap(bag_copy)
    chunks = _chunks(path)
    k = range(len(chunks))[cut_in_chunk]
    # How the recorder's messages fall into chunks depends on timing (a chunk per episode on a quiet machine,
    # seen otherwise under load): cut where an observation is lost, the last such chunk at or before this one.
    while k > 0 and not set().union(*(_observed_in(path, c) for c in chunks[k:])):
        k -= 1
    lost = set().union(*(_observed_in(path, c) for c in chunks[k:]))
    path.write_bytes(path.read_bytes()[: chunks[k].chunk_start_offset + chunks[k].chunk_length // 2])
    stats = ReadStats()
    with pytest.warns(DamagedBagWarning, match=re.escape(str(path))):
        got = load_trajectories(bag_copy, stats)
    assert all(_same(g, f) for g, f in zip(got, full))  # a prefix, each episode intact
    if k == 0:
        assert got == []  # the schemas themselves were in the lost chunk
    else:  # every episode with an observation before the cut and none after it, and only those
        assert lost and [t.provenance.episode_id for t in got] == [
            t.provenance.episode_id for t in full if t.provenance.episode_id not in lost]
    assert stats.damaged == [str(path)]


def _observed_in(path, index) -> set:
    """The episodes with an observation in one chunk, read from the chunk's own records by mcap's reader.
    Observations, not every message: an episode that loses only an action's message stays complete (the
    next observation says what the bridge executed), and a chunk's time range can overlap another's."""
    from mcap.reader import make_reader
    from mcap.records import Message
    from mcap.stream_reader import StreamReader, breakup_chunk
    from mcap_ros2.decoder import DecoderFactory

    from last_ros import contract

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        f.seek(index.chunk_start_offset)
        chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
    ids, factory = set(), DecoderFactory()
    for record in breakup_chunk(chunk):
        if isinstance(record, Message):
            channel = summary.channels[record.channel_id]
            schema = summary.schemas[channel.schema_id]
            if schema.name == contract.TYPES[contract.OBSERVATION]:
                ids.add(factory.decoder_for(channel.message_encoding, schema)(record.data).episode_id)
    return ids


def test_corrupt_chunk_costs_only_its_episodes(recorded, bag_copy):
    full = load_trajectories(recorded[0])
    path = _mcap(bag_copy)
    chunks = _chunks(path)
    assert len(chunks) >= len(full)  # a chunk per completed episode
    # a chunk that holds some episodes' observations, preferably not all of them and not the first (with the
    # schemas; the summary repeats them): how messages fall into chunks depends on timing. Under load the
    # recorder may take every observation before the actions that complete their episodes, and the first
    # chunk holds them all (seen twice at three workers); the reader then loses that chunk's episodes only
    held = [(c, ids) for c in chunks if (ids := _observed_in(path, c))]
    victim, touched = min(held, key=lambda h: (len(h[1]) == len(full), h[0] is chunks[0]))
    data = bytearray(path.read_bytes())
    middle = victim.chunk_start_offset + victim.chunk_length // 2
    data[middle:middle + 8] = bytes(b ^ 0xFF for b in data[middle:middle + 8])
    path.write_bytes(bytes(data))
    with pytest.warns(DamagedBagWarning, match=f"{re.escape(str(path))}.*chunk at byte {victim.chunk_start_offset}"):
        got = load_trajectories(bag_copy)
    assert sorted(t.provenance.episode_id for t in got) == sorted(
        t.provenance.episode_id for t in full if t.provenance.episode_id not in touched)
    assert all(_same(g, next(f for f in full if f.key[1] == g.key[1])) for g in got)


@pytest.mark.ros
def test_recorder_killed_mid_recording_keeps_completed_episodes(tmp_path):
    from last_ros.nodes.processes import NodeProcess

    bag = tmp_path / "bag"
    rec = NodeProcess("recorder", "/crash", {"bag": str(bag), "episodes": 1000})
    bridge = NodeProcess("env_bridge", "/crash", {"driver": "expert", "levels": list(LEVELS), "episodes": 500,
                                                  "seed": SEED})
    try:
        wait_for(lambda: any("recorded 4/" in line for line in rec.lines), 60, "4 recorded episodes")
        os.kill(rec.proc.pid, signal.SIGKILL)
        rec.wait(10)
    finally:
        bridge.stop()
        rec.stop()
    assert not (bag / "metadata.yaml").exists()  # the file was never finished
    stats = ReadStats()
    with pytest.warns(DamagedBagWarning, match=re.escape(str(_mcap(bag)))):
        got = load_trajectories(bag, stats)
    assert len(got) >= 4
    assert [t.provenance.seed for t in got] == [SEED + i for i in range(len(got))]
    assert all(t.success for t in got)


def test_foreign_bag_is_a_clear_error(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    folder = tmp_path / "chatter"
    with Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        w.write(conn, 1, store.serialize_cdr(store.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    with pytest.raises(ForeignBagError, match=rf"{re.escape(str(folder))}.*no last_ros_msgs/msg/Observation"):
        load_trajectories(folder)


def test_schema_missing_a_field_is_named(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "old.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema("last_ros_msgs/msg/Observation", "ros2msg", b"uint32 episode_id\nuint32 step\n")
        cid = w.register_channel("/observation", "cdr", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b"\x00\x01\x00\x00" + bytes(8))
        w.finish()
    with pytest.raises(ForeignBagError, match=r"lacks field\(s\) level, seed, image"):
        load_trajectories(path)


def test_not_an_mcap_and_missing_paths(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(4096))
    with pytest.raises(BagError, match=re.escape(str(junk))):
        load_trajectories(junk)
    with pytest.raises(BagError, match="no such bag"):
        load_trajectories(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="no .mcap file"):
        load_trajectories(tmp_path / "empty")


@pytest.mark.ros
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_recorder_finishes_the_file_on_sigint_and_sigterm(tmp_path, sig):
    import warnings

    from last_ros.nodes.processes import NodeProcess

    bag = tmp_path / "bag"
    ns = f"/sig{int(sig)}"
    rec = NodeProcess("recorder", ns, {"bag": str(bag), "episodes": 1000})
    bridge = NodeProcess("env_bridge", ns, {"driver": "expert", "levels": list(LEVELS), "episodes": 500, "seed": SEED})
    try:
        wait_for(lambda: any("recorded 3/" in line for line in rec.lines), 60, "3 recorded episodes")
        rec.proc.send_signal(sig)
        assert rec.wait(20) == 0, "\n".join(rec.lines)
    finally:
        bridge.stop()
        rec.stop()
    assert (bag / "metadata.yaml").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error", DamagedBagWarning)  # a finished file: no damage
        got = load_trajectories(bag)
    assert len(got) >= 3


@pytest.mark.ros
def test_skills_stored_after_their_episode_ended_still_join_it(tmp_path):
    """Messages of one step travel on different topics: a skill may reach the recorder after the
    observation that completed its episode, even in a later chunk. The reader joins it all the same."""
    import numpy as np
    from rclpy.serialization import serialize_message

    from last_ros import contract
    from last_ros.data import BagWriter
    from last_ros_msgs.msg import Action, Observation, Skill

    topics = {f"/s/{t}": contract.TYPES[t] for t in contract.TYPES}
    w = BagWriter(tmp_path / "bag", topics)
    image = np.zeros(147, np.uint8)

    def put(topic, msg):
        w.write(f"/s/{topic}", serialize_message(msg))

    put("observation", Observation(episode_id=0, step=0, level="BabyAI-GoTo-v0", seed=3, image=image, mission="go"))
    put("skill", Skill(episode_id=0, step=0, skill=4, beta=True))
    put("action", Action(episode_id=0, step=0, action=2, source="policy"))
    put("action", Action(episode_id=0, step=1, action=1, source="policy"))
    put("observation", Observation(episode_id=0, step=1, level="BabyAI-GoTo-v0", seed=3, image=image, mission="go",
                                   last_action=2))
    put("observation", Observation(episode_id=0, step=2, level="BabyAI-GoTo-v0", seed=3, image=image, mission="go",
                                   last_action=1, terminated=True, reward=0.5))
    w.flush()  # the recorder ends a chunk at every completed episode
    put("skill", Skill(episode_id=0, step=1, skill=4, beta=False))
    put("skill", Skill(episode_id=7, step=0, skill=1, beta=True))  # a stray: no episode of its own
    w.close()
    stats = ReadStats()
    (t,) = load_trajectories(tmp_path / "bag", stats)
    assert t.skills.tolist() == [4, 4] and t.betas.tolist() == [True, False] and t.actions.tolist() == [2, 1]
    assert stats.incomplete == 0 and t.success


def test_a_growing_bag_read_as_it_grows_gives_each_episode_once_when_it_is_complete(recorded, tmp_path):
    """BagTail (what last-rl --graph reads the recorders' bags with) on a bag that grows a few bytes at a
    time, cut anywhere, even inside a record: every episode comes back once, as soon as its chunk is
    whole, the same as reading the finished file."""
    from last_ros.data import BagTail

    full = load_trajectories(recorded[0])
    data = _mcap(recorded[0]).read_bytes()
    ends = [c.chunk_start_offset + c.chunk_length for c in _chunks(_mcap(recorded[0]))]
    growing = tmp_path / "growing.mcap"
    growing.write_bytes(b"")
    tail, got, when = BagTail(growing), [], []
    for size in sorted(set(range(0, len(data), 211)) | {len(data)} | {e - 1 for e in ends} | set(ends)):
        growing.write_bytes(data[:size])
        new = tail.new_episodes()
        got += new
        when += [size] * len(new)
    assert len(got) == len(full) and all(_same(g, f) for g, f in zip(got, full))
    assert all(g.actions.tolist() == f.actions.tolist() and (g.images == f.images).all() for g, f in zip(got, full))
    # episode i is whole at the end of the i-th episode's chunk (the first chunks hold the schemas)
    assert when == sorted(when) and all(w in ends for w in when)
