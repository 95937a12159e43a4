"""pretrained/'s checkpoints load and act as they did when they were exported: a change that breaks loading
or acting on them fails here. `python tests/test_pretrained.py --record` writes pretrained/outcomes.json
(after a new export)."""

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUTCOMES = ROOT / "pretrained" / "outcomes.json"
SEEDS, MAX_STEPS = 2, 64  # per evaluation level: a few seconds in all


def play(name: str) -> list[dict]:
    from last_ros.agent import Checkpoint
    from last_ros.envs.levels import EVAL_LEVELS, eval_seeds
    from last_ros.evaluate import run_in_process

    ckpt = Checkpoint(ROOT / "pretrained" / f"{name}.pt")
    return [{"level": r.level, "seed": r.seed, "success": r.success, "steps": r.steps, "actions": r.actions}
            for lv in EVAL_LEVELS for r in run_in_process(ckpt, lv, eval_seeds(lv, SEEDS), max_steps=MAX_STEPS)]


def test_the_pretrained_checkpoints_play_the_episodes_recorded_at_export():
    want = json.loads(OUTCOMES.read_text())
    for name in ("last", "bc"):
        got = play(name)
        assert [(e["level"], e["seed"]) for e in got] == [(e["level"], e["seed"]) for e in want[name]]
        same = sum(g == w for g, w in zip(got, want[name]))
        # Every one, on the machine that exported them; another CPU's kernels may flip a near-tied argmax
        # in one episode, a broken load or step would change them all.
        assert same >= len(got) - 1, f"{name}: {same} of {len(got)} episodes as recorded at export"


def test_the_pretrained_library_names_each_kept_skill():
    """Captions named the skills only with --demos <the default recording>, which a new user does not have
    (issue 40, point 6): the names are stored in the file."""
    from last_ros.agent import Checkpoint

    ckpt = Checkpoint(ROOT / "pretrained" / "last.pt")
    assert sorted(ckpt.labels) == ckpt.kept and all(ckpt.labels.values()), ckpt.labels


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    OUTCOMES.write_text(json.dumps({name: play(name) for name in ("last", "bc")}) + "\n")
    print(f"wrote {OUTCOMES}")
