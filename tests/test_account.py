"""The bridge's own account and a recording held to it (data/account.py), without ROS: an episode played
in-process is written to an account as env_bridge writes it, rebuilt as the bag reader gives it, and every
kind of difference (a forged end, a changed grid, an episode never played, one lost) is named."""

import dataclasses

import numpy as np
import pytest

from conftest import EVAL_LEVEL
from last_ros.data import Provenance, Trajectory
from last_ros.data.account import Account, audit, disagreements, read_account
from last_ros.envs import Episode



def _play(account, episode_id, seed, actions):
    env = Episode(EVAL_LEVEL)
    first = env.reset(seed)
    account.begin(episode_id, EVAL_LEVEL, seed)
    account.step(first.image, first.direction)
    steps = [first]
    for a in actions:
        steps.append(env.step(a))
        account.step(steps[-1].image, steps[-1].direction, a)
        if steps[-1].done:
            break
    end = steps[-1]
    account.end(end.reward, end.terminated, end.truncated)
    env.close()
    return Trajectory(goal=first.mission, images=np.stack([s.image for s in steps[:-1]]),
                      directions=np.array([s.direction for s in steps[:-1]], np.uint8),
                      actions=np.array(actions[:len(steps) - 1], np.int64),
                      rewards=np.array([s.reward for s in steps[1:]], np.float32), subgoals=[""] * (len(steps) - 1),
                      terminated=end.terminated, truncated=end.truncated,
                      provenance=Provenance("bag", episode_id, EVAL_LEVEL, seed), final_image=end.image,
                      final_direction=end.direction)


def test_a_recording_agrees_with_its_account_and_every_difference_is_named(tmp_path):
    account = Account(tmp_path / "a.jsonl")
    trajs = [_play(account, 0, 480000, [0, 2, 2, 1]), _play(account, 1, 480001, [2, 2])]
    account.close()
    told = read_account(tmp_path / "a.jsonl")
    assert disagreements(trajs, told) == [] and audit([("w0", trajs, tmp_path / "a.jsonl")]) == ""

    a, b = trajs
    won = dataclasses.replace(a, actions=a.actions[:1], rewards=np.array([1.0], np.float32), terminated=True,
                              images=a.images[:1], directions=a.directions[:1])  # a forged end at step 1
    grid = a.final_image.copy()
    grid[0, 0, 0] += 1
    seen = dataclasses.replace(a, final_image=grid)  # one observation changed
    foreign = dataclasses.replace(b, provenance=Provenance("bag", 2**32 - 1, EVAL_LEVEL, 480001))
    assert disagreements([won, b], told)[0].startswith(f"episode 0 ({EVAL_LEVEL} seed 480000): actions [0] where "
                                                       "the bridge says [0, 2, 2, 1], reward 1.0 where")
    assert "observations" in disagreements([seen, b], told)[0] and len(disagreements([seen, b], told)) == 1
    assert disagreements([a, foreign], told) == [
        f"episode 4294967295 ({EVAL_LEVEL} seed 480001): recorded, but the bridge never played it",
        f"episode 1 ({EVAL_LEVEL} seed 480001): the bridge played it (2 steps), the recording lacks it"]
    message = audit([("w0", [won, foreign], tmp_path / "a.jsonl")])
    assert message.startswith("3 recorded episode(s) disagree with their bridge's own account") and "w0: episode 0" in message


def test_a_damaged_account_is_named_and_a_cut_last_line_is_not_an_episode(tmp_path):
    path = tmp_path / "a.jsonl"
    account = Account(path)
    traj = _play(account, 0, 480000, [2])
    account.close()
    path.write_text(path.read_text() + '{"episode_id": 1, "lev')  # a bridge killed while writing
    assert disagreements([traj], read_account(path)) == []
    path.write_text('not json\n' + path.read_text())
    with pytest.raises(ValueError, match=r"a\.jsonl:1: not a line of a bridge's account"):
        read_account(path)
    with pytest.raises(ValueError, match="cannot read the bridge's account"):
        read_account(tmp_path / "none.jsonl")
