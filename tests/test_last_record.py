"""last-record: workers side by side in their own namespaces, disjoint seeds, a summary."""

import subprocess

from conftest import SEED
from last_ros.data import load_trajectories
from last_ros.envs import demonstrate


def test_two_workers_record_disjoint_seeds_and_summarise(tmp_path):
    out = tmp_path / "demos"
    levels = ["BabyAI-GoToLocal-v0", "BabyAI-PickupLoc-v0"]
    r = subprocess.run(["last-record", "--levels", ",".join(levels), "--episodes", "3", "--workers", "2",
                        "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["logs", "w0", "w1"]
    trajs = load_trajectories(out)
    by_bag = {}
    for t in trajs:
        by_bag.setdefault(t.provenance.bag.split("/")[-2], []).append((t.provenance.level, t.provenance.seed))
    # worker 0 takes seeds SEED, SEED+2, ...; worker 1 takes SEED+1, ...; 3 per level in all
    assert sorted(by_bag["w0"]) == sorted((lv, s) for lv in levels for s in (SEED, SEED + 2))
    assert sorted(by_bag["w1"]) == sorted((lv, SEED + 1) for lv in levels)
    for t in trajs:
        assert t.actions.tolist() == demonstrate(t.provenance.level, t.provenance.seed)[1]
    assert "episodes   6 complete" in r.stdout and "bot success 100.0%" in r.stdout
    assert f"{out}/ (2 file(s)" in r.stdout

    again = subprocess.run(["last-record", "--levels", levels[0], "--episodes", "1", "--out", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "never overwritten" in again.stderr
    assert len(load_trajectories(out)) == 6
