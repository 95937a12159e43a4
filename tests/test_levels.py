"""The level lists and seed ranges: one place, consistent with minigrid's registry."""

import pytest

from conftest import cli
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
    r = cli("last-record", "--list-levels", check=True)
    assert r.stdout.split() == list(TRAIN_LEVELS)
    assert "BabyAI-BossLevel-v0" in r.stderr  # named as held out


def test_last_record_rejects_eval_seeds_and_unknown_levels(tmp_path):
    r = cli("last-record", "--levels", "BabyAI-GoTo-v0", "--seed-start", "5", "--out", tmp_path / "o")
    assert r.returncode == 2 and "reserved for evaluation" in r.stderr
    r = cli("last-record", "--levels", "BabyAI-Nope-v0", "--out", tmp_path / "o")
    assert r.returncode == 2 and "BabyAI-Nope-v0" in r.stderr
    assert not (tmp_path / "o").exists()
    r = cli("last-record", "--levels", "BabyAI-GoToLocal-v0,BabyAI-PickupLoc-v0,BabyAI-GoToLocal-v0", "--out",
            tmp_path / "o")
    assert r.returncode == 2 and "--levels: BabyAI-GoToLocal-v0 given more than once" in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


def test_each_evaluation_level_has_its_own_seeds_below_the_training_range():
    from last_ros.envs.levels import eval_seeds

    ranges = {lv: set(eval_seeds(lv, 100)) for lv in EVAL_LEVELS + ("BabyAI-GoTo-v0",)}
    for a in ranges:
        assert max(ranges[a]) < TRAIN_SEED_START and len(ranges[a]) == 100
        for b in ranges:
            assert a == b or not ranges[a] & ranges[b], (a, b)
    assert list(eval_seeds("BabyAI-BossLevel-v0", 3)) == [0, 1, 2]  # stable: results stay comparable
    assert list(eval_seeds("BabyAI-MiniBossLevel-v0", 2, first=9_998)) == [19_998, 19_999]  # the block's last two
    for n, first in ((10_001, 0), (2, 9_999), (1, -1)):
        with pytest.raises(ValueError):
            eval_seeds("BabyAI-BossLevel-v0", n, first)


def test_agent_view_equals_minigrids_observation_at_every_step():
    """envs.babyai.agent_view replaces minigrid's gen_obs in every env we make: the same image, cell for cell,
    along random episodes with doors, walls at the grid's edge, boxes and carried objects."""
    import numpy as np
    from minigrid.minigrid_env import MiniGridEnv

    from last_ros.envs.babyai import agent_view, make_env

    rng = np.random.default_rng(0)
    steps = carrying = doors_open = 0
    for level in ("BabyAI-BossLevel-v0", "BabyAI-UnlockPickup-v0", "BabyAI-KeyCorridorS3R3-v0",
                  "BabyAI-BlockedUnlockPickup-v0", "BabyAI-PutNextLocal-v0", "BabyAI-GoToRedBallNoDists-v0",
                  "BabyAI-MoveTwoAcrossS8N9-v0", "BabyAI-SynthLoc-v0"):
        env = make_env(level, 200)
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            for _ in range(200):
                # turns, forward, pickup, drop, toggle (no done: episodes run to the limit)
                obs, _, terminated, truncated, _ = env.step(int(rng.choice(6, p=[.2, .2, .3, .1, .1, .1])))
                expected = MiniGridEnv.gen_obs(env.unwrapped)["image"]  # minigrid's own, by its class
                assert np.array_equal(obs["image"], expected), (level, seed, steps)
                assert np.array_equal(agent_view(env.unwrapped), expected)
                steps += 1
                carrying += env.unwrapped.carrying is not None
                doors_open += bool(((obs["image"][..., 0] == 4) & (obs["image"][..., 2] == 0)).any())
                if terminated or truncated:
                    break
        env.close()
    assert steps > 3000 and carrying > 100 and doors_open > 100, (steps, carrying, doors_open)


def test_the_fast_bot_is_minigrids_bot_step_for_step():
    """envs.bot.Bot (the demonstrator and the oracle's bot) against minigrid's BabyAIBot, side by side on the
    same episodes: the same action or the same error, the same cells searched and the same map of what is
    seen after every step, where the agent follows the bot and where it does not (advising mode)."""
    import numpy as np
    from minigrid.utils.baby_ai_bot import BabyAIBot

    from last_ros.envs.babyai import Episode
    from last_ros.envs.bot import Bot

    rng = np.random.default_rng(0)
    steps = errors = 0
    for level in ("BabyAI-BossLevel-v0", "BabyAI-MiniBossLevel-v0", "BabyAI-SynthSeq-v0", "BabyAI-KeyCorridorS3R3-v0",
                  "BabyAI-PutNextLocal-v0", "BabyAI-UnlockPickup-v0", "BabyAI-GoToImpUnlock-v0"):
        for seed in range(2):
            episodes = [Episode(level), Episode(level)]
            for episode in episodes:
                episode.reset(seed)
            bots, told = [BabyAIBot(episodes[0].env), Bot(episodes[1].env)], None
            while True:
                said = []
                for bot in bots:
                    try:
                        said.append(int(bot.replan(told)))
                    except Exception as exc:  # the bot's assertions on states it did not expect
                        said.append(repr(exc))
                assert said[0] == said[1], (level, seed, steps, said)
                assert bots[0].bfs_step_counter == bots[1].bfs_step_counter, (level, seed, steps)
                assert np.array_equal(bots[0].vis_mask, bots[1].vis_mask), (level, seed, steps)
                if isinstance(said[0], str):
                    errors += 1
                    break
                told = int(rng.integers(6)) if rng.random() < 0.1 else None  # a tenth of steps off its plan
                done = [episode.step(said[0] if told is None else told).done for episode in episodes][0]
                steps += 1
                if done:
                    break
            for episode in episodes:
                episode.close()
    assert steps > 500, steps


@pytest.mark.parametrize("levels, says", [
    ("BabyAI-GoToLocal-v0,BabyAI-GoToLocal-v0", "--levels: BabyAI-GoToLocal-v0 given more than once"),
    ("BabyAI-GoToLocl-v0", "unknown BabyAI level 'BabyAI-GoToLocl-v0'; did you mean BabyAI-GoToLocal-v0"),
])
def test_last_demo_refuses_its_levels_before_it_starts_or_writes_anything(tmp_path, levels, says):
    out = tmp_path / "demo"
    r = cli("last-demo", "--levels", levels, "--out", out)
    assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not out.exists()


@pytest.mark.parametrize("argv", [
    ["last-record", "--levels", "BabyAI-Nope-v0", "--out", "{out}"],
    ["last-record", "--levels", "BabyAI-GoToLocal-v0", "--episodes", "0", "--out", "{out}"],
    ["last-train", "{demos}", "--method", "nope", "--out", "{out}"],
    ["last-train", "{nope}", "--out", "{out}"],
    ["last-train", "{demos}", "--segmentation", "nope", "--out", "{out}"],
    ["last-eval", "{nope}", "--in-process", "--out", "{out}"],
    ["last-eval", "{ckpt}", "--levels", "BabyAI-Nope-v0", "--out", "{out}"],
    ["last-video", "{nope}", "--out", "{out}"],
    ["last-video", "{demos}", "--checkpoint", "{nope}", "--out", "{out}"],
    ["last-skills", "{ckpt}", "--demos", "{nope}", "--out", "{out}"],
    ["last-skills", "{nope}", "--demos", "{demos}", "--out", "{out}"],
    ["last-rl", "--checkpoint", "{ckpt}", "--level", "BabyAI-Nope-v0", "--out", "{out}"],
    ["last-export", "{nope}", "{out}/x.pt"],
    ["last-experiment", "--root", "{out}", "--methods", "nope"],
], ids=lambda argv: " ".join(a.strip("{}") for a in argv[:4]))
def test_every_cli_checks_its_inputs_before_it_writes_anything(demo_bag, tmp_path, argv):
    """`./last demo --levels BabyAI-GoToLocl-v0` started nodes and left demo.json, so the corrected command was
    refused (issue 40, point 4); last-train on a bag that is not there left --out holding its .lock. A bad
    level, bag, checkpoint, method or segmentation is refused (status 2, no traceback) with no --out made."""
    from conftest import ROOT

    out = tmp_path / "out"
    fill = {"{out}": str(out), "{demos}": str(demo_bag), "{nope}": str(tmp_path / "nope"),
            "{ckpt}": str(ROOT / "pretrained" / "last.pt")}
    args = [fill.get(a, a.replace("{out}", str(out))) for a in argv]
    r = cli(*args)
    assert r.returncode == 2 and "Traceback" not in r.stderr, (args, r.stdout[-500:], r.stderr[-1500:])
    assert not out.exists(), (args, list(out.iterdir()))
