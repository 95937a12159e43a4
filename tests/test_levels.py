"""The level lists and seed ranges: one place, consistent with minigrid's registry."""

import subprocess

import pytest

from last_ros.envs.babyai import babyai_levels
from last_ros.envs.levels import EVAL_LEVELS, EXCLUDED_LEVELS, TRAIN_LEVELS, TRAIN_SEED_START, check_train_seed


def test_train_set_is_the_registry_minus_evaluation_and_exclusions():
    registry = set(babyai_levels())
    assert set(TRAIN_LEVELS) == registry - set(EVAL_LEVELS) - set(EXCLUDED_LEVELS)
    assert len(TRAIN_LEVELS) == len(set(TRAIN_LEVELS)) == 82
    for held_out in EVAL_LEVELS + ("BabyAI-BossLevelNoUnlock-v0", "BabyAI-SynthS5R2-v0"):
        assert held_out not in TRAIN_LEVELS


def test_evaluation_seeds_are_refused_for_demonstrations():
    check_train_seed(TRAIN_SEED_START)
    with pytest.raises(ValueError, match="reserved for evaluation"):
        check_train_seed(TRAIN_SEED_START - 1)


def test_list_levels_prints_the_training_set():
    r = subprocess.run(["last-record", "--list-levels"], capture_output=True, text=True, check=True)
    assert r.stdout.split() == list(TRAIN_LEVELS)
    assert "BabyAI-BossLevel-v0" in r.stderr  # named as held out


def test_last_record_rejects_eval_seeds_and_unknown_levels(tmp_path):
    r = subprocess.run(["last-record", "--levels", "BabyAI-GoTo-v0", "--seed-start", "5", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "reserved for evaluation" in r.stderr
    r = subprocess.run(["last-record", "--levels", "BabyAI-Nope-v0", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "BabyAI-Nope-v0" in r.stderr
    assert not (tmp_path / "o").exists()


def test_each_evaluation_level_has_its_own_seeds_below_the_training_range():
    from last_ros.envs.levels import eval_seeds

    ranges = {lv: set(eval_seeds(lv, 100)) for lv in EVAL_LEVELS + ("BabyAI-GoTo-v0",)}
    for a in ranges:
        assert max(ranges[a]) < TRAIN_SEED_START and len(ranges[a]) == 100
        for b in ranges:
            assert a == b or not ranges[a] & ranges[b], (a, b)
    assert list(eval_seeds("BabyAI-BossLevel-v0", 3)) == [0, 1, 2]  # stable: results stay comparable
    with pytest.raises(ValueError):
        eval_seeds("BabyAI-BossLevel-v0", 10_001)
