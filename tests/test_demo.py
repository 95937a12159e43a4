"""The README's main job, on a tiny default: record through the nodes, segment, draw; a rerun reuses it."""

import subprocess


def test_last_demo_runs_and_reruns_quickly(tmp_path):
    out = tmp_path / "demo"
    cmd = ["last-demo", "--out", str(out), "--levels", "BabyAI-GoToLocal-v0,BabyAI-PickupLoc-v0", "--episodes", "2",
           "--epochs", "2"]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert first.returncode == 0, first.stdout + first.stderr
    assert "episodes   4 complete" in first.stdout and "episodes   4," in first.stdout
    png = out / "segmentation.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "reusing the recording" in again.stdout
    assert "this run   0 episode(s) segmented" in again.stdout
