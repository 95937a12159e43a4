"""The README's main job, on a tiny default: record through the nodes, segment, train LAST and BC,
evaluate both through the nodes, print the table; a rerun reuses every stage."""

import subprocess

import pytest

from conftest import cli

pytestmark = [pytest.mark.ros, pytest.mark.slow]  # records and evaluates through the nodes


def test_last_demo_runs_and_reruns_quickly(tmp_path):
    out = tmp_path / "demo"
    cmd = ["last-demo", "--out", str(out), "--levels", "BabyAI-GoToLocal-v0,BabyAI-PickupLoc-v0", "--episodes", "2",
           "--epochs", "2", "--eval-episodes", "1", "--eval-max-steps", "8"]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr[-3000:]
    assert "episodes   4 complete" in first.stdout and "episodes   4," in first.stdout
    png = out / "segmentation.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for run in ("last", "bc"):
        assert (out / run / "checkpoint.pt").is_file()
    # its own two models beside pretrained/'s, each row saying which it is, and a film of a pretrained episode
    assert "episodes   20 in" in first.stdout and "through the nodes (1 worker(s))" in first.stdout
    table = first.stdout.rsplit("== summary ==", 1)[1]
    assert "LAST (paper)" in table and all(f"\n{m} " in table for m in ("last", "bc", "pretrained-last",
                                                                         "pretrained-bc"))
    assert "a check that the pipeline runs, not a result" in table and "pretrained/README.md" in table
    assert sorted(p.name for p in (out / "eval" / "bags").iterdir()) == ["bc", "last", "pretrained-bc",
                                                                          "pretrained-last"]
    (film,) = (out / "videos").glob("*.mp4")
    assert f"video                    {film}" in first.stdout
    again = cli(*cmd)  # reuses every stage, so it starts no node: in this process, as are the refusals below
    assert again.returncode == 0 and "reusing the recording" in again.stdout
    assert "this run   0 episode(s) segmented" in again.stdout and "reusing the evaluation" in again.stdout
    assert again.stdout.rsplit("== summary ==", 1)[1] == table
    # other data or training than the folder holds: refused at once, naming what differs (never reused, and
    # never advice that last-demo has no flag for)
    for change, says in [(["--episodes", "3"], "episodes 2 there, 3 now"), (["--epochs", "3"], "epochs 2 there, 3 now"),
                         (["--levels", "BabyAI-GoToLocal-v0"], "levels ['BabyAI-GoToLocal-v0', 'BabyAI-PickupLoc-v0'] "
                                                              "there, ['BabyAI-GoToLocal-v0'] now")]:
        r = cli(*cmd + change)
        assert r.returncode == 2 and r.stderr.strip() == (
            f"last-demo: {out} holds a demo made with other settings ({says}); delete it to start over, or give "
            "another --out"), (change, r.stdout, r.stderr)
    (out / "demo.json").unlink()  # a folder from before the settings were kept: judged by its recording
    r = cli(*cmd + ["--episodes", "3"])
    assert r.returncode == 2 and "(episodes 2 there, 3 now)" in r.stderr, r.stderr
