"""Videos of recorded episodes, rebuilt by replaying each one's level, seed and actions in minigrid.

ROS-free. A bag holds symbolic observations, not pictures: each frame is minigrid's own rendering of
the replayed state (the whole grid, the agent's field of view highlighted), and the replayed
observation must equal the recorded one at every step, so a video never shows what did not happen.
Over each frame: the mission, the step and the action taken from it, and for an episode a skill node
drove, the skill in force (with its library label where one is given) and a mark where beta = 1.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.trajectory import Provenance, Trajectory
from ..envs import ACTION_NAMES
from ..envs.babyai import Episode
from ..runs import Stopped
from .config import VideoConfig

LINE = 17  # pixels per caption line; the band above the grid holds the mission (up to 2 lines) and 2 more
NEW_SKILL = (255, 200, 40)  # the colour of a skill that begins at this step (beta = 1)


class ReplayMismatch(ValueError):
    """The simulator, replaying a recorded episode, reached an observation, a reward or an end other than the
    recorded ones."""


def replay_frames(traj: Trajectory, tile_size: int = 16, max_steps: int | None = None) -> list[np.ndarray]:
    """The T + 1 rendered frames of a recorded episode (before each action, and after the last), its
    replayed symbolic observation and reward checked against the recorded ones at every step, and how it
    ended against how the recording says it did. `max_steps`: the step limit it was played under, if not the
    level's own (BabyAI's reward for a success depends on it)."""
    where = f"{traj.provenance.bag}: episode {traj.provenance.episode_id} ({traj.provenance.level} seed " \
            f"{traj.provenance.seed})"
    env = Episode(traj.provenance.level, max_steps)
    try:
        view = env.reset(traj.provenance.seed)
        frames = []
        for t in range(len(traj) + 1):
            image, direction = ((traj.final_image, traj.final_direction) if t == len(traj) or traj.images is None
                                else (traj.images[t], traj.directions[t]))
            if image is not None and not np.array_equal(view.image, image):
                raise ReplayMismatch(f"{where}: step {t}: the replayed view differs from the recorded one "
                                     f"({int((view.image != image).any(-1).sum())} of 49 cells)")
            if direction is not None and view.direction != int(direction):
                raise ReplayMismatch(f"{where}: step {t}: the replayed agent faces {view.direction}, the "
                                     f"recorded one {int(direction)}")
            frames.append(env.frame(tile_size))
            if t < len(traj):
                if view.terminated:
                    raise ReplayMismatch(f"{where}: the replayed episode ended at step {t}, the recorded one goes on "
                                         f"to step {len(traj)}")
                view = env.step(int(traj.actions[t]))
                if not np.isclose(view.reward, float(traj.rewards[t]), atol=1e-6):
                    raise ReplayMismatch(f"{where}: step {t + 1}: the replayed reward is {view.reward:g}, the "
                                         f"recorded one {float(traj.rewards[t]):g}")
        # how it ended: a recorded success or failure is the simulator's own; a step limit (the level's, or
        # the evaluation's cap, which the replay does not know) cuts an episode the simulator has not ended
        if view.terminated != traj.terminated or (traj.truncated and view.terminated):
            said = "terminated" if traj.terminated else "truncated" if traj.truncated else "not ended"
            raise ReplayMismatch(f"{where}: the recording says the episode {said} at step {len(traj)}, the "
                                 f"replay {'terminated' if view.terminated else 'did not end'} there")
        return frames
    finally:
        env.close()


def captions(traj: Trajectory, labels: dict[int, str] | None = None) -> list[tuple[list[str], bool]]:
    """Per frame, its caption lines and whether a skill begins there."""
    labels = labels or {}
    outcome = "success" if traj.success else "truncated" if traj.truncated else "failure"
    out = []
    for t in range(len(traj) + 1):
        lines = [f"step {t} | action: {ACTION_NAMES[int(traj.actions[t])]}" if t < len(traj) else
                 f"step {t} | end: {outcome}"]
        new = False
        if traj.skills is not None and t < len(traj):
            k, new = int(traj.skills[t]), bool(traj.betas[t])
            name = f"skill {k}" if k >= 0 else "skill (not received)"
            lines.append(f"{'new ' if new else ''}{name}" + (f": {labels[k]}" if k in labels else ""))
        elif t < len(traj) and traj.subgoals and traj.subgoals[t]:
            lines.append(f"expert: {traj.subgoals[t]}")
        out.append((lines, new))
    return out


def annotate(frame: np.ndarray, mission: str, lines: list[str], new_skill: bool = False) -> np.ndarray:
    """`frame` below a caption band: the mission (wrapped to two lines), then `lines`, the second of
    which is the skill's; a skill that begins here is marked in colour. Both sides rounded up to a
    multiple of 16, which video encoders want."""
    from PIL import Image, ImageDraw

    h, w = frame.shape[:2]
    width, height = -(-w // 16) * 16, -(-(h + 4 * LINE + 8) // 16) * 16
    canvas = Image.new("RGB", (width, height), (20, 20, 20))
    canvas.paste(Image.fromarray(frame), (0, height - h))
    draw = ImageDraw.Draw(canvas)
    font = _font()
    for i, text in enumerate(_wrap(mission, width - 12, 2)):
        draw.text((6, 4 + LINE * i), text, fill=(170, 200, 255), font=font)
    for i, text in enumerate(lines):
        colour = NEW_SKILL if new_skill and i == 1 else (235, 235, 235)
        draw.text((6, 4 + LINE * (2 + i)), _wrap(text, width - 12, 1)[0], fill=colour, font=font)
    if new_skill:
        draw.rectangle([0, height - h, width - 1, height - 1], outline=NEW_SKILL, width=3)
    return np.asarray(canvas)


@functools.cache
def _font():
    from PIL import ImageFont

    return ImageFont.load_default(size=13)


@functools.lru_cache(maxsize=4096)  # an episode repeats its mission and skill lines frame after frame
def _wrap(text: str, width: int, most: int) -> tuple[str, ...]:
    """`text` in lines that fit `width` pixels, at most `most` of them, the last cut with an ellipsis."""
    from PIL import Image, ImageDraw

    draw, font = ImageDraw.Draw(Image.new("RGB", (1, 1))), _font()
    lines, words = [], text.split()
    while words and len(lines) < most:
        line = words.pop(0)
        while words and draw.textlength(f"{line} {words[0]}", font=font) <= width:
            line += " " + words.pop(0)
        lines.append(line)
    if words or (lines and draw.textlength(lines[-1], font=font) > width):
        last = lines[-1]
        while last and draw.textlength(last + "...", font=font) > width:
            last = last[:-1]
        lines[-1] = last + "..."
    return tuple(lines) or ("",)


def episode_frames(traj: Trajectory, labels: dict[int, str] | None = None, tile_size: int = 16,
                   max_steps: int | None = None) -> list[np.ndarray]:
    """The captioned frames of one recorded episode (ReplayMismatch if it does not replay)."""
    return [annotate(f, traj.goal, lines, new)
            for f, (lines, new) in zip(replay_frames(traj, tile_size, max_steps), captions(traj, labels))]


def write_video(frames: list[np.ndarray], path: Path, fps: float = 4.0) -> Path:
    """MP4 (H.264, by the ffmpeg that imageio-ffmpeg ships) or, for a .gif path, an animated GIF; the
    last frame held a second so the outcome can be read."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":  # a GIF holds its last frame by its duration (repeats would be merged anyway)
        durations = [1000 / fps] * (len(frames) - 1) + [1000 / fps + 1000]
        imageio.mimsave(path, list(frames), duration=durations, loop=0)
    else:
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio's writer runs: a missing one fails here)

        frames = list(frames) + [frames[-1]] * max(1, round(fps))
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, pixelformat="yuv420p",
                                macro_block_size=16, ffmpeg_log_level="error") as w:
            for f in frames:
                w.append_data(f)
    return path


MAX_FPS = 30.0  # the fastest a film plays; past it a long episode loses its middle instead


def fit(frames: list[np.ndarray], fps: float, seconds: float) -> tuple[list[np.ndarray], float, str]:
    """A film of at most about `seconds`: the frames at `fps`, or faster (up to MAX_FPS) where they would run
    longer, or, past that, the first and last steps with a marked cut between them. (frames, fps, what was
    done, "" if nothing)."""
    if not seconds or len(frames) <= fps * seconds:
        return frames, fps, ""
    faster = min(MAX_FPS, len(frames) / seconds)
    if len(frames) <= faster * seconds:
        return frames, faster, f"played at {faster:.0f} steps/s to last about {seconds:g} s"
    keep = int(faster * seconds) // 2
    card = frames[keep].copy()
    card[:] = (card.astype(np.float32) * 0.25).astype(np.uint8)  # the step after the cut, dimmed, and the note
    from PIL import Image, ImageDraw

    canvas = Image.fromarray(card)
    ImageDraw.Draw(canvas).text((8, card.shape[0] // 2), f"... steps {keep}-{len(frames) - keep - 1} cut ...",
                                fill=(255, 230, 90), font=_font())
    out = frames[:keep] + [np.asarray(canvas)] * max(1, round(faster)) + frames[-keep:]
    return out, faster, (f"its first and last {keep} steps at {faster:.0f} steps/s, steps {keep}-"
                         f"{len(frames) - keep - 1} cut (a marked card), to last about {seconds:g} s")


def result_episode(result, episode_id: int = 0) -> Trajectory:
    """An in-process evaluation episode (rollout.EpisodeResult) as a Trajectory to film: its actions,
    skills and outcome, and no recorded observations to check (the simulator made them here)."""
    T = len(result.actions)
    rewards = np.zeros(T, np.float32)
    if T:
        rewards[-1] = result.reward
    return Trajectory(goal=result.mission, images=None, directions=None, actions=np.array(result.actions, np.int64),
                      rewards=rewards, subgoals=[], terminated=not result.truncated, truncated=result.truncated,
                      provenance=Provenance("(in-process)", episode_id, result.level, result.seed),
                      skills=np.array(result.skills, np.int64) if result.skills else None,
                      betas=np.array(result.betas, bool) if result.skills else None)


def video_name(traj: Trajectory, suffix: str = ".mp4", episode_id: bool = True) -> str:
    """<level>_seed<seed>[_ep<episode id in its bag>]_<success|failure><suffix>"""
    level = traj.provenance.level.removeprefix("BabyAI-").removesuffix("-v0")
    outcome = "success" if traj.success else "failure"
    ep = f"_ep{traj.provenance.episode_id}" if episode_id else ""
    return f"{level}_seed{traj.provenance.seed}{ep}_{outcome}{suffix}"


class FilmStopped(Stopped):
    """Films that could not be made: bags or a checkpoint that cannot be read, episodes asked for that are not
    there (status 2), a bag that does not replay (1). The videos written before it stay."""


@dataclass
class Filmed:
    videos: list[tuple[Path, str]]  # each video written, with what to say of it ("the first success", a cut)
    notes: list[str]  # what was asked and not filmed, said rather than left out
    frames: int
    wall: float
    labelled_from: str  # the checkpoint whose skill names caption the films, or ""

    def lines(self) -> str:
        return "\n".join([*self.notes, *(f"video      {p}" + (f" ({said})" if said else "") for p, said in self.videos),
                          f"videos     {len(self.videos)} episode(s), {self.frames} frames in {self.wall:.1f} s "
                          f"({self.frames / max(self.wall, 1e-9):.0f} frames/s), every step replayed as recorded"
                          + (f"; skills labelled from {self.labelled_from}" if self.labelled_from else "")])


def run(cfg: VideoConfig, progress: bool = True) -> Filmed:
    """Film the episodes cfg chooses (last-video after parsing, and last-demo's films). FilmStopped says what
    failed; KeyboardInterrupt comes through with the videos written so far kept."""
    import time

    from ..data import BagError, find_bags, load_trajectories
    from ..models.checkpoint import CheckpointError, load_checkpoint
    from ..progress import Progress
    from ..tvi.library import LABELS, skill_labels, skill_library

    wanted, outcomes, notes = set(cfg.episodes), cfg.outcomes, []
    try:
        cfg.check()
        trajs = [t for path in find_bags(cfg.bags) for t in load_trajectories(path)]
        labels = {}
        if cfg.checkpoint and cfg.demos:
            labels = skill_labels(skill_library(cfg.checkpoint, cfg.demos))
        elif cfg.checkpoint:  # the names stored at training (no nets built to read them)
            labels = load_checkpoint(cfg.checkpoint).get(LABELS, {})
            if not labels:
                notes.append(f"{cfg.checkpoint} holds no names of its skills (trained before they were stored): "
                             "give --demos, the demonstrations it trained on, to name them")
    except (BagError, CheckpointError, ValueError) as exc:
        raise FilmStopped(str(exc), 2) from None
    bags = ", ".join(map(str, cfg.bags))
    chosen = [t for t in trajs if not wanted or t.provenance.episode_id in wanted]
    missing = wanted - {t.provenance.episode_id for t in chosen}
    if missing:
        raise FilmStopped(f"no complete episode {', '.join(map(str, sorted(missing)))} in {bags}", 2)
    firsts = {o: next((t for t in chosen if t.success == (o == "success")), None) for o in outcomes}
    notes += [f"no {o} among the {len(chosen)} episode(s) of {bags}: none filmed"  # said, not silently left out
              for o, t in firsts.items() if t is None]
    if outcomes:
        chosen = [t for t in firsts.values() if t is not None]
        if not chosen:
            return Filmed([], notes, 0, 0.0, "")
    chosen = chosen[:cfg.limit or None]
    if not chosen:
        raise FilmStopped(f"no complete episode in {bags}", 2)
    suffix = ".gif" if cfg.gif else ".mp4"
    first = {id(t): o for o, t in firsts.items() if t is not None}
    bar = Progress(len(chosen), "videos", "ep", progress)
    videos, frames, t0 = [], 0, time.perf_counter()
    try:
        for traj in chosen:
            pictures = episode_frames(traj, labels, cfg.tile_size, cfg.max_steps or None)
            bag = Path(traj.provenance.bag).parent.name if len(cfg.bags) > 1 else ""
            pictures, fps, fitted = fit(pictures, cfg.fps, cfg.max_seconds)
            path = write_video(pictures, cfg.out / bag / video_name(traj, suffix), fps)
            said = ([f"the first {first[id(traj)]}"] if id(traj) in first else []) + ([fitted] if fitted else [])
            videos.append((path, "; ".join(said)))
            frames += len(pictures)
            bar.update(1)
    except ReplayMismatch as exc:
        raise FilmStopped(str(exc), 1) from None
    except OSError as exc:
        raise FilmStopped(f"{cfg.out}: not written ({exc.strerror or exc})", 2) from None
    finally:
        bar.close()
    return Filmed(videos, notes, frames, time.perf_counter() - t0, cfg.checkpoint if labels else "")
