"""last-experiment end to end on its --quick setting: every stage through to RESULTS.md, then a rerun
that reuses every stage, and a changed evaluation setting that reruns the evaluation only."""

import subprocess


def test_quick_experiment_reports_and_reruns_only_what_changed(tmp_path):
    root, results = tmp_path / "x", tmp_path / "docs" / "RESULTS.md"
    cmd = ["last-experiment", "--quick", "--root", str(root), "--results", str(results), "--methods", "last,bc",
           "--seeds", "1", "--lambdas", "0.1"]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    for stage in ("start train last-lam0.1-s0", "start train bc-s0", "start val bc-s0", "start eval bc-s0"):
        assert stage in first.stdout, stage
    text = results.read_text()
    assert "| LAST (paper) | | 36 | 34 | 48 | 66 | 32 | 43 |" in text and "| **last** | 1 |" in text
    assert "## LAST - BC, paired by level and evaluation seed" in text and "The claims, checked:" in text
    assert "## Validation (the choices)" in text and "## The skill libraries" in text
    assert (results.parent / "results" / "success.png").read_bytes()[:4] == b"\x89PNG"
    assert (results.parent / "results" / "last_library.png").exists()

    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "start " not in again.stdout  # every stage reused

    more = subprocess.run(cmd + ["--eval-episodes", "4"], capture_output=True, text=True, timeout=600)
    assert more.returncode == 0, more.stdout[-3000:]
    assert "start eval" in more.stdout and "start train" not in more.stdout and "start val" not in more.stdout
