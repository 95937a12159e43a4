"""last-video: a bag's episodes as videos, each rebuilt by replaying its level, seed and actions, checked
against the recorded observations at every step."""

import dataclasses

import numpy as np
import pytest

from last_ros.cli.video import main as video
from last_ros.data import load_trajectories
from last_ros.evaluate.video import ReplayMismatch, captions, episode_frames, replay_frames


def _frames(path):
    import imageio.v2 as imageio

    if path.suffix == ".gif":
        frames = imageio.mimread(path)
        return len(frames), frames[0]
    reader = imageio.get_reader(path)
    try:
        return reader.count_frames(), reader.get_data(0)
    finally:
        reader.close()


def test_a_demonstration_bag_gives_one_video_per_episode_of_every_step(demo_bag, tmp_path, capsys):
    trajs = load_trajectories(demo_bag)
    assert video([str(demo_bag), "--out", str(tmp_path), "--no-progress", "--fps", "4"]) == 0
    out = capsys.readouterr().out
    assert f"videos     {len(trajs)} episode(s)" in out and "every step replayed as recorded" in out
    for t in trajs:
        level = t.provenance.level.removeprefix("BabyAI-").removesuffix("-v0")
        path = tmp_path / f"{level}_seed{t.provenance.seed}_ep{t.provenance.episode_id}_success.mp4"
        count, first = _frames(path)
        assert count == len(t) + 1 + 4  # a frame before each action, the end, and the end held a second
        assert first.shape[0] % 16 == 0 and first.shape[1] % 16 == 0 and first.mean() > 20  # not blank
    assert video([str(demo_bag), "--out", str(tmp_path / "gif"), "--episodes", "1", "--gif", "--no-progress"]) == 0
    (gif,) = (tmp_path / "gif").glob("*_ep1_*.gif")
    assert _frames(gif)[0] == len(trajs[1]) + 1  # its last frame held by its duration


def test_an_episode_that_does_not_replay_names_the_episode_and_the_step(demo_bag):
    traj = next(t for t in load_trajectories(demo_bag) if len(t) > 4)
    assert len(replay_frames(traj)) == len(traj) + 1
    actions = traj.actions.copy()
    actions[2] = 0 if actions[2] != 0 else 1  # another turn, or a turn instead of a step: a different view
    with pytest.raises(ReplayMismatch, match=rf"episode {traj.provenance.episode_id} .*seed {traj.provenance.seed}\): "
                                             r"step 3: the replayed"):
        replay_frames(dataclasses.replace(traj, actions=actions))
    with pytest.raises(ReplayMismatch, match="step 0"):
        replay_frames(dataclasses.replace(traj, provenance=dataclasses.replace(traj.provenance, seed=traj.provenance.seed + 1)))


@pytest.mark.parametrize("edit, says", [
    (lambda t: {"rewards": np.where(np.arange(len(t)) == len(t) - 1, 0.0, t.rewards).astype(np.float32)},
     "the replayed reward is"),  # a success made a failure
    (lambda t: {"terminated": False, "truncated": True}, "the recording says the episode truncated"),
    (lambda t: {"actions": t.actions[:-1], "rewards": t.rewards[:-1], "images": t.images[:-1],
                "directions": t.directions[:-1], "final_image": None, "final_direction": None},
     "the recording says the episode terminated at step"),  # its winning step cut off, the end kept
])
def test_an_edited_outcome_does_not_replay(demo_bag, edit, says):
    """last-video filmed a bag whose done flag or final reward was edited as "every step replayed as
    recorded"."""
    traj = next(t for t in load_trajectories(demo_bag) if len(t) > 4 and t.success)
    with pytest.raises(ReplayMismatch, match=rf"episode {traj.provenance.episode_id} .*: {says}"):
        replay_frames(dataclasses.replace(traj, **edit(traj)))


def test_a_skill_driven_episode_shows_each_skill_and_marks_where_one_begins(demo_bag):
    traj = load_trajectories(demo_bag)[0]
    T = len(traj)
    skills = np.array([4] * 2 + [9] * (T - 2))
    betas = np.array([True, False, True] + [False] * (T - 3))
    driven = dataclasses.replace(traj, skills=skills, betas=betas)
    lines = captions(driven, {9: "open the door"})
    assert lines[0] == (["step 0 | action: " + lines[0][0][0].split(": ")[1], "new skill 4"], True)
    assert lines[2][0][1] == "new skill 9: open the door" and lines[2][1]
    assert lines[3][0][1] == "skill 9: open the door" and not lines[3][1]
    assert lines[T][0] == [f"step {T} | end: success"]
    frames = episode_frames(driven, {9: "open the door"})
    # the frame where a skill begins is framed in colour; the next is not
    assert not np.array_equal(frames[2][-2, :], frames[3][-2, :])
    with pytest.raises(SystemExit):
        video([str(demo_bag), "--demos", str(demo_bag)])  # labels need the checkpoint they belong to


def test_no_such_episode_is_a_clear_error(demo_bag, tmp_path, capsys):
    assert video([str(demo_bag), "--out", str(tmp_path), "--episodes", "99", "--no-progress"]) == 2
    assert "no complete episode 99" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_a_long_episode_fits_a_minute_faster_then_with_a_marked_cut():
    """A 2,880-step BossLevel failure made a 12-minute film at 4 fps (issue 40, point 1)."""
    from last_ros.evaluate.video import MAX_FPS, fit

    frames = [np.full((32, 32, 3), i % 250, np.uint8) for i in range(2881)]
    same, fps, said = fit(frames[:200], 4.0, 60)
    assert len(same) == 200 and fps == 4.0 and said == ""  # 50 s at 4 fps: as it was
    faster, fps, said = fit(frames[:1200], 4.0, 60)
    assert len(faster) == 1200 and fps == 20.0 and "played at 20 steps/s" in said
    cut, fps, said = fit(frames, 4.0, 60)
    assert fps == MAX_FPS and len(cut) / fps <= 61 and cut[0] is frames[0] and cut[-1] is frames[-1]
    assert "steps 900-1980 cut" in said


def test_first_of_films_the_first_success_and_says_there_is_no_failure(demo_bag, tmp_path, capsys):
    trajs = load_trajectories(demo_bag)
    assert all(t.success for t in trajs)  # the bot's demonstrations
    assert video([str(demo_bag), "--out", str(tmp_path), "--first-of", "success,failure", "--no-progress"]) == 0
    out = capsys.readouterr().out
    (film,) = tmp_path.glob("*.mp4")
    assert f"video      {film} (the first success)" in out and film.stem.endswith(f"_ep{trajs[0].provenance.episode_id}_success")
    assert f"no failure among the {len(trajs)} episode(s)" in out
    with pytest.raises(SystemExit):  # argparse's error, status 2
        video([str(demo_bag), "--first-of", "wins", "--no-progress"])


def test_a_success_under_a_step_cap_replays_under_that_cap(demo_bag, tmp_path, capsys):
    """The demo filmed its first success (evaluated at --eval-max-steps 128) and failed: BabyAI pays
    1 - 0.9 * steps / max_steps, and the replay used the level's own limit. last-video --max-steps (and
    last-eval --videos, the demo) replay under the cap the episodes were played with."""
    import numpy as np

    traj = next(t for t in load_trajectories(demo_bag) if len(t) > 4 and t.success)
    cap = len(traj) + 10
    rewards = traj.rewards.copy()
    rewards[-1] = np.float32(1 - 0.9 * len(traj) / cap)  # what the bridge recorded under that cap
    capped = dataclasses.replace(traj, rewards=rewards)
    with pytest.raises(ReplayMismatch, match="the replayed reward is"):
        replay_frames(capped)
    assert len(replay_frames(capped, max_steps=cap)) == len(traj) + 1
