"""The expert: subgoals in words, and a bounded episode on seeds where the bot hangs."""

import time

import pytest

from conftest import record_pair
from last_ros.data import ReadStats, load_trajectories
from last_ros.envs import Episode, Expert, ExpertTimeout, demonstrate

HANGS = ("BabyAI-UnlockToUnlock-v0", 1_000_001)  # replan() never returns on this seed


def test_a_hanging_seed_is_interrupted_within_its_budget():
    episode = Episode(HANGS[0])
    episode.reset(HANGS[1])
    expert = Expert(episode, budget_s=0.5)
    t0 = time.perf_counter()
    with pytest.raises(ExpertTimeout):
        expert.start()
        while True:
            action, _ = expert.act()
            episode.step(action)
    assert time.perf_counter() - t0 < 2.0
    # and the same Expert works again on a good seed afterwards
    episode.reset(1_000_000)
    expert.start()
    assert expert.act()[0] in range(7)


def test_bridge_skips_and_reports_a_hanging_seed_and_records_the_rest(tmp_path):
    bag = tmp_path / "bag"
    bridge, _ = record_pair(bag, levels=(HANGS[0],), episodes=2, namespace="/hang", expert_budget_s=0.5)
    log = "\n".join(bridge.lines)
    assert f"skipped seed: {HANGS[0]} seed {HANGS[1]}: the expert overran its time budget" in log
    assert "1 seeds skipped" in log
    stats = ReadStats()
    trajs = load_trajectories(bag, stats)
    assert [t.provenance.seed for t in trajs] == [1_000_000, 1_000_002]  # the next seed took its place
    assert stats.incomplete == 1  # the skipped episode, dropped by the reader
    for t in trajs:
        assert t.actions.tolist() == demonstrate(t.provenance.level, t.provenance.seed)[1]


def test_subgoals_name_objects():
    _, _, subgoals = demonstrate("BabyAI-PutNextLocal-v0", 1_000_000)
    assert "Pickup" in subgoals and "Drop" in subgoals
    assert any(s.startswith("GoNextTo(") and s[9:-1].split()[-1] in ("ball", "box", "key") for s in subgoals)
