"""last-train: step 2, temporal variational inference from recorded, segmented bags.

    last-train data/demos                                  # LAST on the rules segmentation
    last-train data/demos --method lisa --out runs/lisa    # any method: last-train --list-methods
    torchrun --nproc-per-node 2 -m last_ros.cli.train data/demos   # data-parallel (DDP)

Saves a checkpoint every epoch (and resumes from it), logs each epoch to
metrics.csv and TensorBoard, and ends with a summary and pictures.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path


def parse_args(argv=None):
    from ..tvi.config import TrainConfig, TrainRunFlags
    from ..options import add_dataclass_options

    ap = argparse.ArgumentParser(prog="last-train", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--list-methods", action="store_true", help="print every method and its flags, and exit")
    add_dataclass_options(ap, TrainConfig)
    add_dataclass_options(ap, TrainRunFlags)
    return ap, ap.parse_args(argv)


def main(argv=None) -> int:
    ap, args = parse_args(argv)
    from ..models.methods import METHODS

    if args.list_methods:
        for m in METHODS.values():
            print(f"{m.name:<30} {m.to_dict()}")
        return 0
    if not args.bags:
        ap.error("give at least one bag folder")
    from ..tvi.config import TrainConfig, TrainRunFlags
    from ..options import dataclass_from_args

    cfg, flags = dataclass_from_args(TrainConfig, args), dataclass_from_args(TrainRunFlags, args)
    try:
        cfg.check()
    except ValueError as exc:  # one line, as every refusal of last-train
        print(f"last-train: {exc}", file=sys.stderr)
        return 2
    return run(cfg, resume=flags.resume, progress=flags.progress)


def run(cfg, resume: bool = True, progress: bool = True) -> int:
    """Train (tvi/train.py), name the kept skills from the demonstrations, print the summary and draw the
    pictures; the exit status, an error said in one line. last-train after parsing, and last-demo's step 3."""
    from ..data import BagError
    from ..models.checkpoint import CheckpointError, load_checkpoint
    from ..segment.store import SegmentationMismatch, segment_command
    from ..tvi.train import train

    t0 = time.perf_counter()
    try:
        result = train(cfg, resume=resume, progress=progress)
    except (BagError, SegmentationMismatch, CheckpointError, ValueError, OSError) as exc:  # OSError: a full disk
        missing = getattr(exc, "missing", None)  # a segmentation not stored: segment every bag given, not one
        text = (f"{str(exc).split('; run ')[0]}; run `{segment_command(cfg.bags, missing)}`, then this again"
                if missing else str(exc))
        print(f"last-train: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a checkpoint is written whole or not at all: what is there is whole
        ckpt = Path(cfg.out) / "checkpoint.pt"
        kept = (f"{ckpt} holds epoch {load_checkpoint(ckpt)['epoch']} of {cfg.epochs}" if ckpt.exists() else
                "no checkpoint was written yet")
        print(f"\nlast-train: interrupted; {kept}; the same command resumes", file=sys.stderr)
        return 130
    if result is None:  # a DDP rank other than 0
        return 0
    if result["method"].skills:  # named from the demonstrations it trained on, which users of it may not have
        from ..evaluate.library import label_checkpoint

        result["labels"] = label_checkpoint(result["checkpoint"], cfg.bags, cfg.segmentation or None)
    print(report(result, cfg, time.perf_counter() - t0))
    return 0


def report(result, cfg, wall: float) -> str:
    from ..plots import plot_curves, plot_segments, plot_skill_actions

    out = Path(cfg.out)
    h = result["history"][-1] if result["history"] else {}
    ran = (f"{result['ran']} of its {len(result['history'])} epochs in {wall:.0f} s this run" if result["ran"] else
           f"nothing to train: the checkpoint already holds all {len(result['history'])} epochs")
    lines = ["", f"method     {result['method'].name}, {ran} (checkpoint {result['checkpoint']})"]
    if h:
        lines.append(f"accuracy   actions under q {h['acc_q']:.1%}, under a rollout of p {h['acc_p']:.1%} (validation)"
                     if result["method"].skills else f"accuracy   actions {h['acc_q']:.1%} (validation)")
    pictures = [plot_curves(result["history"], out / "curves.png")] if result["history"] else []
    if result["method"].skills:
        kept = result["kept_skills"]
        total = sum(result["usage"].values()) or 1
        f = result["final"]
        # rules, an LLM's or the expert's; none: a boundary allowed at every step (LOVE, ablations)
        initial = (cfg.segmentation or result["method"].segmentation) if result["method"].initial_segmentation \
            else "none, every step"
        lines.append(f"segments   {f['segments']:.1f} per trajectory, against {f['segments_initial']:.1f} in the initial "
                     f"segmentation ({initial}) (every episode, skills from q)")
        lines.append(f"skills     {len(kept)} kept of {len(result['usage'])} used (K={cfg.K}, threshold "
                     f"{cfg.prune_threshold:.0%}): " + ", ".join(f"{k} ({n / total:.0%})" for k, n in list(kept.items())[:12]))
        if result.get("labels"):
            lines.append("names      " + "; ".join(f"{k}: {result['labels'].get(k, '')}" for k in list(kept)[:12])
                         + " (the annotation each over-represents most; stored in the checkpoint)")
        if len(kept) == 1:  # p has nothing to choose: the hierarchy acts as BC
            lines.append("warning    one skill kept: p has nothing to choose and LAST acts as BC. Likely cause: too "
                         f"few demonstrations for K={cfg.K} (the compression term merges everything into one skill); "
                         "record more, or train with a smaller --lambda")
        pictures += _skill_pictures(result, out, plot_segments, plot_skill_actions, initial)
    lines.append("pictures   " + ", ".join(map(str, pictures)))
    lines.append(f"logs       {out / 'metrics.csv'}, {out / 'tensorboard'}")
    return "\n".join(lines)


def _skill_pictures(result, out, plot_segments, plot_skill_actions, initial: str):
    from ..tvi.metrics import infer_skills

    models, method, eps, vocab = result["models"], result["method"], result["val_eps"], result["vocab"]
    decoded = infer_skills(models, eps, result["table"], method, result["K"])
    rows, per_skill = [], defaultdict(Counter)
    for e, (beta, k) in list(zip(eps, decoded)):
        for a, s in zip(e.actions, k):
            per_skill[int(s)][int(a)] += 1
    for e, (beta, k) in list(zip(eps, decoded))[:4]:
        starts = [t for t in range(len(e)) if e.beta_bar[t] or t == 0] + [len(e)]
        pieces = [(s, t, vocab.strings[e.g[s]]) for s, t in zip(starts, starts[1:])]
        ours = [t for t in range(len(e)) if t == 0 or k[t] != k[t - 1]] + [len(e)]
        skills = [(s, t, f"skill {k[s]}") for s, t in zip(ours, ours[1:])]
        goal = vocab.strings[e.goal]
        rows += [(f"{initial}: {goal}", list(e.actions), pieces), (f"{method.name} skills", list(e.actions), skills)]
    return [plot_segments(rows, out / "skills.png", f"validation: the initial segmentation ({initial}) and the learned skills"),
            plot_skill_actions(per_skill, out / "skill_actions.png")]


if __name__ == "__main__":
    sys.exit(main())
