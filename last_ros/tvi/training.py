"""Step 2 as one call: run(TrainConfig) trains (train.py), names the kept skills from the demonstrations it
trained on (library.py), draws the pictures and returns what it made, with the summary last-train prints.
last-train and last-demo call it; last-experiment starts last-train, a process per job."""

from __future__ import annotations

import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from ..runs import Stopped
from .config import TrainConfig


class TrainStopped(Stopped):
    """A training that could not start or go on (a bad bag, a segmentation not stored or not the run's, a
    checkpoint of other settings, a full disk): status 2, the checkpoint already written kept whole."""


@dataclass
class Trained:
    cfg: TrainConfig
    result: dict  # train()'s: the checkpoint, history, kept skills, the models and the validation episodes
    seconds: float
    labels: dict[int, str] = field(default_factory=dict)  # each kept skill's name, stored in the checkpoint
    pictures: list[Path] = field(default_factory=list)

    def lines(self) -> str:
        """The closing summary last-train prints."""
        result, cfg, method = self.result, self.cfg, self.result["method"]
        out = Path(cfg.out)
        h = result["history"][-1] if result["history"] else {}
        ran = (f"{result['ran']} of its {len(result['history'])} epochs in {self.seconds:.0f} s this run"
               if result["ran"] else
               f"nothing to train: the checkpoint already holds all {len(result['history'])} epochs")
        lines = ["", f"method     {method.name}, {ran} (checkpoint {result['checkpoint']})"]
        if h:
            lines.append(f"accuracy   actions under q {h['acc_q']:.1%}, under a rollout of p {h['acc_p']:.1%} "
                         "(validation)" if method.skills else f"accuracy   actions {h['acc_q']:.1%} (validation)")
        if method.skills:
            kept, f = result["kept_skills"], result["final"]
            total = sum(result["usage"].values()) or 1
            lines.append(f"segments   {f['segments']:.1f} per trajectory, against {f['segments_initial']:.1f} in the "
                         f"initial segmentation ({initial(cfg, method)}) (every episode, skills from q)")
            lines.append(f"skills     {len(kept)} kept of {len(result['usage'])} used (K={cfg.K}, threshold "
                         f"{cfg.prune_threshold:.0%}): "
                         + ", ".join(f"{k} ({n / total:.0%})" for k, n in list(kept.items())[:12]))
            if self.labels:
                lines.append("names      " + "; ".join(f"{k}: {self.labels.get(k, '')}" for k in list(kept)[:12])
                             + " (the annotation each over-represents most; stored in the checkpoint)")
            if len(kept) == 1:  # p has nothing to choose: the hierarchy acts as BC
                lines.append("warning    one skill kept: p has nothing to choose and LAST acts as BC. Likely cause: "
                             f"too few demonstrations for K={cfg.K} (the compression term merges everything into one "
                             "skill); record more, or train with a smaller --lambda")
        lines.append("pictures   " + ", ".join(map(str, self.pictures)))
        lines.append(f"logs       {out / 'metrics.csv'}, {out / 'tensorboard'}")
        return "\n".join(lines)


def initial(cfg: TrainConfig, method) -> str:
    """The initial segmentation the run trained from: rules, an LLM's or the expert's; none, a boundary
    allowed at every step (LOVE, the ablations)."""
    return (cfg.segmentation or method.segmentation) if method.initial_segmentation else "none, every step"


def run(cfg: TrainConfig, resume: bool = True, progress: bool = True) -> Trained | None:
    """Train, name the kept skills, draw the pictures; None on a DDP rank other than 0. TrainStopped says
    in one line why it could not; KeyboardInterrupt comes through with the last whole checkpoint kept
    (interrupted() says which epoch)."""
    from ..data import BagError
    from ..models.checkpoint import CheckpointError
    from ..segment.store import SegmentationMismatch, segment_command
    from .train import train

    t0 = time.perf_counter()
    try:
        result = train(cfg, resume=resume, progress=progress)
    except (BagError, SegmentationMismatch, CheckpointError, ValueError, OSError) as exc:  # OSError: a full disk
        missing = getattr(exc, "missing", None)  # a segmentation not stored: segment every bag given, not one
        text = (f"{str(exc).split('; run ')[0]}; run `{segment_command(cfg.bags, missing)}`, then this again"
                if missing else str(exc))
        raise TrainStopped(text, 2) from None
    if result is None:
        return None
    done = Trained(cfg, result, time.perf_counter() - t0)
    if result["method"].skills:  # named from the demonstrations it trained on, which users of it may not have
        from .library import label_checkpoint

        done.labels = label_checkpoint(result["checkpoint"], cfg.bags, cfg.segmentation or None)
    done.pictures = pictures(done)
    return done


def interrupted(cfg: TrainConfig) -> str:
    """What an interrupted run kept: a checkpoint is written whole or not at all."""
    from ..models.checkpoint import load_checkpoint

    ckpt = Path(cfg.out) / "checkpoint.pt"
    return (f"{ckpt} holds epoch {load_checkpoint(ckpt)['epoch']} of {cfg.epochs}" if ckpt.exists() else
            "no checkpoint was written yet")


def pictures(done: Trained) -> list[Path]:
    """The learning curves; with skills, four validation episodes' initial segmentation beside the learned
    skills, and the actions under each skill."""
    from ..plots import plot_curves, plot_segments, plot_skill_actions
    from .metrics import infer_skills

    result, out = done.result, Path(done.cfg.out)
    drawn = [plot_curves(result["history"], out / "curves.png")] if result["history"] else []
    if not result["method"].skills:
        return drawn
    models, method, eps, vocab = result["models"], result["method"], result["val_eps"], result["vocab"]
    decoded = infer_skills(models, eps, result["table"], method, result["K"])
    rows, per_skill = [], defaultdict(Counter)
    for e, (beta, k) in zip(eps, decoded):
        for a, s in zip(e.actions, k):
            per_skill[int(s)][int(a)] += 1
    first = initial(done.cfg, method)
    for e, (beta, k) in list(zip(eps, decoded))[:4]:
        starts = [t for t in range(len(e)) if e.beta_bar[t] or t == 0] + [len(e)]
        pieces = [(s, t, vocab.strings[e.g[s]]) for s, t in zip(starts, starts[1:])]
        ours = [t for t in range(len(e)) if t == 0 or k[t] != k[t - 1]] + [len(e)]
        skills = [(s, t, f"skill {k[s]}") for s, t in zip(ours, ours[1:])]
        goal = vocab.strings[e.goal]
        rows += [(f"{first}: {goal}", list(e.actions), pieces), (f"{method.name} skills", list(e.actions), skills)]
    return drawn + [plot_segments(rows, out / "skills.png",
                                  f"validation: the initial segmentation ({first}) and the learned skills"),
                    plot_skill_actions(per_skill, out / "skill_actions.png")]
