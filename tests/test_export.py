"""last-export: a checkpoint as weights only acts exactly as the original, and no training resumes from it."""

import torch

from conftest import EVAL_LEVEL
from last_ros.agent import Checkpoint
from last_ros.cli.export import main as export
from last_ros.envs.levels import eval_seeds
from last_ros.evaluate import run_in_process
from last_ros.models.checkpoint import load_checkpoint
from last_ros.tvi.runtime import resume_mismatch
from last_ros.tvi.config import TrainConfig


def test_weights_only_act_as_the_checkpoint_and_are_smaller(checkpoints, tmp_path, capsys):
    for method, path in checkpoints.items():
        out = tmp_path / f"{method}.pt"
        assert export([str(path.parent), str(out)]) == 0 and "weights only" in capsys.readouterr().out
        state = torch.load(out, weights_only=True)
        assert "optimizer" not in state and "rng" not in state and "train_episodes" not in state["provenance"]
        assert out.stat().st_size < 0.6 * path.stat().st_size
        seeds = eval_seeds(EVAL_LEVEL, 4)
        want = run_in_process(Checkpoint(path), EVAL_LEVEL, seeds, max_steps=40)
        got = run_in_process(Checkpoint(out), EVAL_LEVEL, seeds, max_steps=40)
        assert [(r.actions, r.skills, r.betas) for r in got] == [(r.actions, r.skills, r.betas) for r in want]
        # it acts; it does not train on
        assert resume_mismatch(load_checkpoint(out), TrainConfig(), [], []) == [
            "the checkpoint holds weights only (last-export): it acts, but no training resumes from it"]


def test_export_never_overwrites_and_names_a_bad_checkpoint(checkpoints, tmp_path, capsys):
    out = tmp_path / "last.pt"
    out.write_bytes(b"keep me")
    try:
        export([str(checkpoints["last"]), str(out)])
    except SystemExit as exc:
        assert exc.code == 2
    assert out.read_bytes() == b"keep me" and "never overwritten" in capsys.readouterr().err
    assert export([str(tmp_path / "nope"), str(tmp_path / "x.pt")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()


def test_export_names_the_skills_of_a_checkpoint_trained_before_names_were_stored(checkpoints, segmented, tmp_path,
                                                                                    capsys):
    """The skill library's names live in the checkpoint (last-train stores them, issue 40 point 6); one
    trained without them is said to be unnamed, and named from --demos, the demonstrations it trained on."""
    from last_ros.tvi.library import skill_labels, skill_library

    plain, named = tmp_path / "plain.pt", tmp_path / "named.pt"
    assert export([str(checkpoints["last"]), str(plain)]) == 0
    assert "not named (trained before names were stored): give --demos" in capsys.readouterr().out
    assert Checkpoint(plain).labels == {}
    assert export([str(checkpoints["last"]), str(named), "--demos", str(segmented)]) == 0
    want = skill_labels(skill_library(checkpoints["last"], [segmented]))
    assert Checkpoint(named).labels == want and sorted(want) == Checkpoint(named).kept
    assert "skills     " + "; ".join(f"{k}: {v}" for k, v in want.items()) in capsys.readouterr().out
