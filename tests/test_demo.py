"""The README's main job, on a tiny default: record through the nodes, segment, train LAST and BC,
evaluate both through the nodes, print the table; a rerun reuses every stage."""

import subprocess

import pytest

from conftest import ROOT, cli

pytestmark = [pytest.mark.ros, pytest.mark.slow]  # records and evaluates through the nodes


def test_last_demo_runs_and_reruns_quickly(tmp_path):
    """Stopped while it records, it says so (130, no traceback); run again, it completes that recording
    (before: it trained on the part it held, 7 of 9) and goes on; a third run reuses every stage."""
    import signal

    from conftest import wait_for
    from last_ros.data import load_trajectories

    out = tmp_path / "demo"
    cmd = ["last-demo", "--out", str(out), "--levels", "BabyAI-GoToLocal-v0,BabyAI-PickupLoc-v0", "--episodes", "2",
           "--epochs", "2", "--eval-episodes", "1", "--eval-max-steps", "8"]
    cut = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:  # stopped once its recorder is up: anywhere from no episode to all four recorded
        wait_for(lambda: (out / "bags" / "logs" / "recorder_w0.log").exists() or cut.poll() is not None, 120,
                 "the recorder to start")
        cut.send_signal(signal.SIGINT)
        _, stderr = cut.communicate(timeout=60)
    finally:
        if cut.poll() is None:
            cut.kill()
            cut.communicate()
    assert cut.returncode in (0, 130) and "Traceback" not in stderr, (cut.returncode, stderr[-2000:])
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr[-3000:]
    assert "episodes   4 complete" in first.stdout and "episodes   4," in first.stdout
    pairs = sorted((t.provenance.level, t.provenance.seed) for t in load_trajectories(out / "bags"))
    assert len(pairs) == 4 and len(set(pairs)) == 4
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
    films = sorted((out / "videos").glob("*.mp4"))  # its first success and first failure, each said as such
    said = [line for line in first.stdout.splitlines() if line.startswith("video (first ")]
    assert films and len(said) == len(films), first.stdout[-3000:]
    for f, line in zip(films, said):
        assert line.startswith(f"video (first {f.stem.rsplit('_', 1)[1]})") and line.endswith(str(f)), line
    # its skills captioned with the names stored in the file, with no training data (issue 40, point 6)
    assert any(line.endswith("skills labelled from " + str(ROOT / "pretrained" / "last.pt"))
               for line in first.stdout.splitlines()), first.stdout[-3000:]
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
