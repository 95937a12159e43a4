"""last-export's work: a trained checkpoint as weights only, its skills named (ROS-free).

    run(ExportConfig(checkpoint, out)) -> Exported
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .config import ExportConfig


@dataclass
class Exported:
    source: Path  # the checkpoint file read
    out: Path
    epoch: int | None
    skills: bool  # whether the checkpoint keeps skills
    names: dict  # {skill: name}, empty where it keeps none or they were never stored

    def lines(self) -> str:
        mib = lambda p: p.stat().st_size / 2**20  # noqa: E731
        text = (f"exported   {self.source} ({mib(self.source):.1f} MiB) -> {self.out} ({mib(self.out):.1f} MiB, "
                f"weights only), epoch {self.epoch}")
        if self.skills:
            text += "\nskills     " + ("; ".join(f"{k}: {v}" for k, v in self.names.items()) if self.names else
                                      "not named (trained before names were stored): give --demos to name them")
        return text


def run(cfg: ExportConfig) -> Exported:
    """Write cfg.out: cfg.checkpoint without what only a resumed training reads, its skills named from
    cfg.demos where it holds no names. CheckpointError, ValueError or OSError (a full disk) say what failed;
    nothing is written then."""
    from ..models.checkpoint import checkpoint_file, load_checkpoint, save_checkpoint, weights_only
    from ..tvi.library import LABELS, with_labels

    cfg.check()
    state = load_checkpoint(cfg.checkpoint)
    if cfg.demos:
        state = with_labels(state, cfg.checkpoint, cfg.demos)
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, weights_only(state))
    return Exported(checkpoint_file(cfg.checkpoint), out, state.get("epoch"), bool(state.get("kept_skills")),
                    state.get(LABELS, {}))
