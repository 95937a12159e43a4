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

from ..evaluate.config import VideoConfig
from ..options import RunFlags, add_dataclass_options, dataclass_from_args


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
    """last-video after parsing: evaluate.video.run, what it wrote printed; the exit status, an error said in
    one line."""
    from ..evaluate.video import FilmStopped, run as film

    try:
        filmed = film(cfg, progress=progress)
    except FilmStopped as exc:
        print(f"last-video: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:
        print(f"\ninterrupted: the videos written so far are in {cfg.out}", file=sys.stderr)
        return 130
    print(filmed.lines())
    return 0


if __name__ == "__main__":
    sys.exit(main())
