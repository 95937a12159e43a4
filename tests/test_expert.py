"""The expert: subgoals in words, a budget counted in the bot's own work, and recordings that do not
depend on the machine's load."""

import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import record_pair
from last_ros.data import ReadStats, load_trajectories
from last_ros.envs import Episode, Expert, ExpertOverBudget, demonstrate

HANGS = ("BabyAI-UnlockToUnlock-v0", 1_000_001)  # replan() never returns on this seed


def _overrun(budget):
    """Run the bot on the hanging seed until it overruns `budget`: (step, work) where it stopped."""
    episode = Episode(HANGS[0])
    step = episode.reset(HANGS[1])
    expert = Expert(episode, budget=budget)
    with pytest.raises(ExpertOverBudget, match=f"budget {budget}"):
        expert.start()
        while True:
            action, _ = expert.act()
            step = episode.step(action)
    return step.step, expert.work, expert, episode


def test_a_hanging_seed_stops_at_the_same_point_of_its_planning_budget_every_time():
    first = _overrun(100_000)
    again = _overrun(100_000)
    assert first[:2] == again[:2]
    assert 100_000 <= first[1] < 100_000 + 4 * 22 * 22  # overshot by at most one search of the grid
    # and the same Expert works again on a good seed afterwards, with its work counted anew
    _, _, expert, episode = first
    episode.reset(1_000_000)
    expert.start()
    assert expert.act()[0] in range(7) and 0 < expert.work < 100_000


def test_a_budget_below_one_cell_is_refused():
    with pytest.raises(ValueError, match="planning budget 0"):
        Expert(Episode(HANGS[0]), budget=0)


@pytest.mark.ros
def test_bridge_skips_and_reports_a_hanging_seed_and_records_the_rest(tmp_path):
    bag = tmp_path / "bag"
    bridge, _ = record_pair(bag, levels=(HANGS[0],), episodes=2, namespace="/hang", expert_budget=100_000)
    log = "\n".join(bridge.lines)
    assert f"skipped seed: {HANGS[0]} seed {HANGS[1]}: the expert overran its planning budget (" in log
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


def _record(out, hog: bool):
    """last-record on two levels with a budget that some seeds overrun, optionally loaded: it and its nodes
    kept to one core, which a busy process shares (half of a core at most, and the suite's other tests
    besides; a hog per core beside an unpinned recording cost the suite as much again): (its stdout, the
    bags read back)."""
    core = {min(os.sched_getaffinity(0))}
    pin = (lambda: os.sched_setaffinity(0, core)) if hog else None
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=pin)] if hog else []
    try:
        # Budget 25,000 cells: BossLevel seed 1000001 (24,350) is kept and 1000004 (40,772) skipped, on
        # UnlockToUnlock the hanging seeds 1000001, 3, 5 and 6; a wall-clock budget would flip the near ones.
        r = subprocess.run(["last-record", "--levels", "BabyAI-BossLevel-v0,BabyAI-UnlockToUnlock-v0",
                            "--episodes", "5", "--expert-budget", "25000", "--out", str(out), "--no-progress"],
                           capture_output=True, text=True, timeout=300, preexec_fn=pin)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    return r.stdout, load_trajectories(out)


@pytest.mark.ros
@pytest.mark.slow
def test_the_same_command_records_the_same_episodes_under_load(tmp_path):
    quiet_out, quiet = _record(tmp_path / "quiet", hog=False)
    busy_out, busy = _record(tmp_path / "busy", hog=True)
    skipped = [line for line in quiet_out.splitlines() if line.startswith("skipped")]
    assert skipped == [line for line in busy_out.splitlines() if line.startswith("skipped")]
    assert "5 seed(s)" in skipped[0] and "BabyAI-BossLevel-v0 seed 1000004" in skipped[0]
    key = lambda t: (t.provenance.level, t.provenance.seed)  # noqa: E731
    quiet, busy = sorted(quiet, key=key), sorted(busy, key=key)
    assert [key(t) for t in quiet] == [key(t) for t in busy] == \
        [("BabyAI-BossLevel-v0", s) for s in (1000000, 1000001, 1000002, 1000003, 1000005)] + \
        [("BabyAI-UnlockToUnlock-v0", s) for s in (1000000, 1000002, 1000004, 1000007, 1000008)]
    for a, b in zip(quiet, busy):
        assert a.goal == b.goal and a.subgoals == b.subgoals, key(a)
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.images, b.images), key(a)
        assert np.array_equal(a.directions, b.directions) and np.array_equal(a.rewards, b.rewards), key(a)
