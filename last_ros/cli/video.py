"""last-video: MP4s (or GIFs) of the episodes in a bag, demonstrations or evaluation runs.

No images are stored in a bag: each episode is replayed in minigrid from its level, seed and recorded
actions, and each replayed observation is checked against the recorded one (a mismatch is an error
naming the episode and the step). Over the frames: the mission, the step, the action, and for an
episode a skill node drove, the skill in force and a mark where beta = 1; with --checkpoint, each
skill's name (the annotation it over-represents most in the demonstrations it trained on, stored in
the checkpoint at training; --demos names an older checkpoint's).

    last-video runs/demo/bags                                  # every episode, one MP4 each
    last-video runs/eval/bags/last --episodes 0,3 --gif         # two episodes as GIFs (ids: episodes.jsonl)
    last-video runs/eval/bags/last --checkpoint runs/train/last --limit 5
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..options import RunFlags, add_dataclass_options, dataclass_from_args, option
from ..progress import Progress


@dataclass
class VideoConfig:
    """last-video's settings: which episodes of the bags, filmed how."""

    bags: list[str] = option([], "bag folders, .mcap files or folders of bags", positional=True, required=True)
    out: Path = option(Path("runs/videos"), "where the videos go")
    episodes: list = option([], "only these episode ids, as the recorder numbered them (default: every episode)",
                            item=int)
    limit: int = option(0, "at most this many videos (0: no limit)")
    first_of: list = option([], "film the first episode (in recording order) of each outcome named, success "
                            "and/or failure, each said as such; the films are chosen by outcome only when asked")
    max_seconds: float = option(60.0, "a film lasts at most about this long: a long episode plays faster (up to 30 "
                                "steps/s), then loses its middle to a marked cut, said in the output (0: no bound)")
    gif: bool = option(False, "animated GIFs instead of MP4s (for READMEs and issues)")
    fps: float = option(4.0, "steps per second")
    tile_size: int = option(16, "pixels per grid cell")
    max_steps: int = option(0, "the step limit the episodes were played under (last-eval --max-steps), which a "
                            "success's reward depends on; 0: each level's own")
    checkpoint: str = option("", "the checkpoint that drove the episodes: names its skills (the names stored at "
                             "training)")
    demos: list = option([], "with --checkpoint: name its skills from these demonstrations instead (a checkpoint "
                         "trained before names were stored)")

    @property
    def outcomes(self) -> list[str]:
        return [o.strip() for o in self.first_of if o.strip()]

    def check(self) -> None:
        """ValueError naming the first setting that cannot work, before any bag is read."""
        if not self.bags:
            raise ValueError("give at least one bag folder")
        if self.fps <= 0 or self.tile_size < 4 or self.limit < 0 or self.max_seconds < 0 or self.max_steps < 0:
            raise ValueError("--fps must be positive, --tile-size at least 4 and --limit, --max-seconds and "
                             "--max-steps not negative")
        outcomes = self.outcomes
        if any(o not in ("success", "failure") for o in outcomes) or len(set(outcomes)) < len(outcomes):
            raise ValueError(f"--first-of {','.join(self.first_of)!r}: success, failure or both")
        if self.demos and not self.checkpoint:
            raise ValueError("--demos labels a checkpoint's skills: give --checkpoint too")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="last-video", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 2)[2])
    add_dataclass_options(ap, VideoConfig)
    add_dataclass_options(ap, RunFlags)
    return ap, ap.parse_args(argv)


def main(argv=None) -> int:
    ap, parsed = parse_args(argv)
    cfg = dataclass_from_args(VideoConfig, parsed)
    try:
        cfg.check()
    except ValueError as exc:
        ap.error(str(exc))
    return run(cfg, progress=dataclass_from_args(RunFlags, parsed).progress)


def run(cfg: VideoConfig, progress: bool = True) -> int:
    """Film the chosen episodes and print what was written; the exit status, an error said in one line.
    last-video after parsing, and last-demo's films."""
    from ..data import BagError, find_bags, load_trajectories
    from ..evaluate.library import LABELS, skill_labels, skill_library
    from ..evaluate.video import ReplayMismatch, episode_frames, fit, video_name, write_video
    from ..models.checkpoint import CheckpointError, load_checkpoint

    wanted, outcomes = set(cfg.episodes), cfg.outcomes
    try:
        trajs = [t for path in find_bags(cfg.bags) for t in load_trajectories(path)]
        labels = {}
        if cfg.checkpoint and cfg.demos:
            labels = skill_labels(skill_library(cfg.checkpoint, cfg.demos))
        elif cfg.checkpoint:  # the names stored at training (no nets built to read them)
            labels = load_checkpoint(cfg.checkpoint).get(LABELS, {})
            if not labels:
                print(f"{cfg.checkpoint} holds no names of its skills (trained before they were stored): give "
                      "--demos, the demonstrations it trained on, to name them")
    except (BagError, CheckpointError, ValueError) as exc:
        print(f"last-video: {exc}", file=sys.stderr)
        return 2
    chosen = [t for t in trajs if not wanted or t.provenance.episode_id in wanted]
    missing = wanted - {t.provenance.episode_id for t in chosen}
    if missing:
        print(f"last-video: no complete episode {', '.join(map(str, sorted(missing)))} in "
              f"{', '.join(map(str, cfg.bags))}", file=sys.stderr)
        return 2
    firsts = {o: next((t for t in chosen if t.success == (o == "success")), None) for o in outcomes}
    for o, t in firsts.items():
        if t is None:  # said, not silently left out
            print(f"no {o} among the {len(chosen)} episode(s) of {', '.join(map(str, cfg.bags))}: none filmed")
    if outcomes:
        chosen = [t for t in firsts.values() if t is not None]
        if not chosen:
            return 0
    chosen = chosen[:cfg.limit or None]
    if not chosen:
        print(f"last-video: no complete episode in {', '.join(map(str, cfg.bags))}", file=sys.stderr)
        return 2
    suffix = ".gif" if cfg.gif else ".mp4"
    bar = Progress(len(chosen), "videos", "ep", progress)
    written, notes, frames, t0 = [], [], 0, time.perf_counter()
    try:
        for traj in chosen:
            pictures = episode_frames(traj, labels, cfg.tile_size, cfg.max_steps or None)
            bag = Path(traj.provenance.bag).parent.name if len(cfg.bags) > 1 else ""
            pictures, fps, fitted = fit(pictures, cfg.fps, cfg.max_seconds)
            written.append(write_video(pictures, cfg.out / bag / video_name(traj, suffix), fps))
            notes.append(fitted)
            frames += len(pictures)
            bar.update(1)
    except ReplayMismatch as exc:
        print(f"last-video: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"last-video: {cfg.out}: not written ({exc.strerror or exc})", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: {len(written)} video(s) written to {cfg.out}", file=sys.stderr)
        return 130
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    first = {id(t): o for o, t in firsts.items() if t is not None}
    for traj, path, note in zip(chosen, written, notes):
        said = ([f"the first {first[id(traj)]}"] if id(traj) in first else []) + ([note] if note else [])
        print(f"video      {path}" + (f" ({'; '.join(said)})" if said else ""))
    print(f"videos     {len(written)} episode(s), {frames} frames in {wall:.1f} s ({frames / max(wall, 1e-9):.0f} "
          f"frames/s), every step replayed as recorded" + (f"; skills labelled from {cfg.checkpoint}" if labels
                                                           else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
