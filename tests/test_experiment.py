"""last-experiment end to end on its --quick setting: every stage through to RESULTS.md from two
processes on one root, then a rerun that reuses every stage, online RL added on top of the trained
checkpoints, and a changed evaluation setting that plans the evaluation only."""

import csv
import json
import subprocess

import pytest
import torch

from conftest import cli


def test_a_smoke_run_writes_only_under_its_own_root(tmp_path, monkeypatch):
    """--quick from a checkout wrote its 0% tables over docs/RESULTS.md: its root is a temp folder, and
    the report goes to <root>/RESULTS.md unless --results names a file."""
    from last_ros.experiment.config import QUICK_ROOT

    (tmp_path / "docs").mkdir()
    monkeypatch.chdir(tmp_path)
    r = cli("last-experiment", "--quick", "--status")
    assert r.returncode == 0, r.stderr
    assert f"report    {QUICK_ROOT}/RESULTS.md" in r.stdout and tmp_path.as_posix() not in QUICK_ROOT
    r = cli("last-experiment", "--quick", "--root", tmp_path / "x", "--status")
    assert f"report    {tmp_path}/x/RESULTS.md" in r.stdout
    r = cli("last-experiment", "--root", tmp_path / "y", "--results", "docs/RESULTS.md", "--status")
    assert "report    docs/RESULTS.md" in r.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["docs", "x", "y"]  # the roots named, nothing else
    assert not list((tmp_path / "docs").iterdir())


@pytest.mark.ros
@pytest.mark.slow
def test_quick_experiment_reports_and_reruns_only_what_changed(tmp_path):
    """Two last-experiment --quick on one root at once (a second terminal, a resumed sitting while one still
    runs): each job runs once, the second waiting for the first's instead of running or deleting them, and both
    write the same report. Then a rerun reuses every stage, online RL added runs RL only, and a changed
    evaluation setting plans the evaluation only. (One test: two experiments would record and train twice.)"""
    root, results = tmp_path / "x", tmp_path / "docs" / "RESULTS.md"
    cmd = ["last-experiment", "--quick", "--root", str(root), "--results", str(results), "--methods", "last,bc",
           "--seeds", "1", "--lambdas", "0.1", "--studies", "tau_final=0.5"]
    bad = cli(*cmd[:-1] + ["tau_finale=0.5"])  # the refusal and the status run no job: in this process
    assert bad.returncode == 2 and "--studies 'tau_finale=0.5': give setting=value" in bad.stderr
    before = cli(*cmd + ["--status"])
    assert before.returncode == 0, before.stderr[-2000:]
    assert "record    0 of 1 chunks" in before.stdout and "train     3 jobs: 3 to do" in before.stdout
    assert "evaluate  after validation" in before.stdout and not list(root.glob("demos-*"))
    # one job at a time each, so that each has the other's jobs to wait for; logs are files: neither waits on
    # a full pipe of the other's
    other = tmp_path / "b" / "RESULTS.md"
    logs = [tmp_path / f"{name}.log" for name in ("a", "b")]
    procs = [subprocess.Popen(argv + ["--jobs", "1"], stdout=log.open("w"), stderr=subprocess.STDOUT)
             for argv, log in zip((cmd, cmd[:5] + [str(other)] + cmd[6:]), logs)]
    for p in procs:
        p.wait(900)
    outs = [log.read_text() for log in logs]
    assert [p.returncode for p in procs] == [0, 0], outs[0][-3000:] + outs[1][-3000:]
    both = outs[0] + outs[1]
    assert both.count("] record 3 levels") == 1
    for job in ("train last-lam0.1-s0", "train bc-s0", "val bc-s0 ", "eval bc-s0 ", "val last-lam0.1-s0 ",
                "eval last-lam0.1-s0 ", "train last-lam0.1-tau-final0.5-s0", "val last-lam0.1-tau-final0.5-s0 ",
                "eval last-lam0.1-tau-final0.5-s0 "):
        assert both.count(f"start {job}") == 1, job
    # Table 1 with App. E's LAST is written before the variant study trains
    study = "start train last-lam0.1-tau-final0.5-s0"
    assert all(out.index("Table 1 so far") < out.index(study) for out in outs if study in out)
    # a job's log keeps every sitting's run of it, each under a heading; one log per evaluation (the seeds'
    # names hold a "."; they once shared "last-lam0.log")
    assert all(p.read_text().startswith("== ") for p in root.glob("train/*/train.log"))
    assert len(list(root.glob("val-*/*.log"))) == 3 and len(list(root.glob("eval-*/*.log"))) == 3
    # validation is read for its tables: no pictures there, the evaluations' own as last-eval draws them
    assert not list(root.glob("val-*/*/*.png")) and len(list(root.glob("eval-*/*/success.png"))) == 3
    assert all((p.parent / "table.md").is_file() for p in root.glob("val-*/*/episodes.jsonl"))
    tau = [float(r["tau"]) for r in csv.DictReader(open(next(root.glob("train/last-lam0.1-tau-final0.5-s0-*"))
                                                            / "metrics.csv"))]
    assert tau == [1.0, 0.5]  # annealed from --tau to --tau-final over the epochs
    text = results.read_text()
    assert text.split("## Table 1")[1].split("##")[0] == other.read_text().split("## Table 1")[1].split("##")[0]
    assert "| mdl | 0.1 | tau_final=0.5 |" in text
    assert "| LAST (paper) | | 36 | 34 | 48 | 66 | 32 | 43 |" in text and "| **last** | 1 |" in text
    assert "## LAST - BC, paired by level and evaluation seed" in text and "The claims, checked:" in text
    assert "## Validation (the choices)" in text and "## The skill libraries" in text
    assert (results.parent / "results" / "success.png").read_bytes()[:4] == b"\x89PNG"
    assert (results.parent / "results" / "last_library.png").exists()
    # the report's wall time is the union of the sittings' intervals: the two ran at once and count once
    from last_ros.experiment.report import wall_time

    timings = json.loads((root / "timings.json").read_text())
    spans = list(timings["sittings"].values())
    assert len(spans) == 2 and wall_time(timings) < sum(b - a for a, b in spans)
    assert wall_time({"sittings": {"a": [0, 10], "b": [5, 20], "c": [30, 31]}, "total": 4}) == 25

    again = cli(*cmd)  # runs no job (or it would fail below): in this process
    assert again.returncode == 0 and "start " not in again.stdout  # every stage reused
    assert again.stdout.count("] written ") == 1  # the report once: no "so far" table of a study already trained

    # online RL added: RL runs, nothing before it (that RL settings leave the evaluations' folders alone:
    # test_options.py)
    rl_flags = ["--rl-tasks", "BabyAI-GoToLocal-v0", "--rl-methods", "last"]  # flat's own RL: tests/test_rl.py
    rl = subprocess.run(cmd + rl_flags, capture_output=True, text=True, timeout=600)
    assert rl.returncode == 0, rl.stdout[-3000:] + rl.stderr[-3000:]
    assert "start rl GoToLocal-v0 last-s1" in rl.stdout
    assert "start eval" not in rl.stdout and "start train" not in rl.stdout and "start val" not in rl.stdout
    status = cli(*cmd + rl_flags, "--status").stdout
    for line in ("record    1 of 1 chunks", "train     3 jobs: 3 done", "validate  3 jobs: 3 done",
                 "chosen    LAST with", "evaluate  3 jobs: 3 done", "rl        2 jobs: 2 done", "report    "):
        assert line in status, status
    # another evaluation setting: the evaluations are to do again, and nothing before them
    status = cli(*cmd + rl_flags, "--eval-episodes", "4", "--status").stdout
    for line in ("train     3 jobs: 3 done", "validate  3 jobs: 3 done", "evaluate  3 jobs: 3 to do",
                 "rl        2 jobs: 2 done"):
        assert line in status, status
    text = results.read_text()
    assert "## Online RL on downstream tasks (step 4)" in text and "| method | GoToLocal | avg |" in text
    assert "\n| last | " in text
    assert (results.parent / "results" / "rl_GoToLocal.png").read_bytes()[:4] == b"\x89PNG"
    # the band is the mean over the seeds' own curves: it starts at their first evaluation and ends at their last
    rows = list(csv.DictReader(open(results.parent / "results" / "rl_curves.csv")))
    for method in ("last",):
        curves = [torch.load(p, weights_only=True)["curve"]
                  for p in sorted(root.glob(f"rl-*/GoToLocal-v0/{method}-s*/rl_state.pt"))]
        assert len(curves) == 2, method
        mine = [r for r in rows if r["method"] == method]
        assert len(mine) >= 2 and [int(r["steps"]) for r in mine] == sorted(int(r["steps"]) for r in mine)
        for r, i in ((mine[0], 0), (mine[-1], -1)):
            assert abs(float(r["success"]) - sum(c[i]["success"] for c in curves) / 2) < 1e-4
        assert all(float(r["low95"]) <= float(r["success"]) <= float(r["high95"]) and r["seeds"] == "2"
                   for r in mine)


def test_the_lambda_study_draws_a_line_per_compression_term(tmp_path):
    """App. E's term and the code length against fitted priors, each at three lambdas: the second term's
    lines are in both pictures (each differs from the one of App. E's term alone)."""
    from last_ros.plots import plot_lambda

    terms = (("mdl", (13, 13, 7), 0.5), ("mdl-prior", (15, 9, 4), 0.6))  # (term, skills kept per lambda, success)
    rows = [{"compression": c, "lambda": lam, "kept": k, "segments": 6.0 + lam, "segments_initial": 6.9, "val": v,
             "eval": (v, v - 0.05, v + 0.05)} for c, ks, v in terms for lam, k in zip((0.01, 0.1, 1.0), ks)]
    both = plot_lambda(rows, tmp_path / "skills.png", tmp_path / "success.png")
    alone = plot_lambda(rows[:3], tmp_path / "skills_mdl.png", tmp_path / "success_mdl.png")
    for a, b in zip(both, alone):
        assert a.read_bytes()[:4] == b.read_bytes()[:4] == b"\x89PNG" and a.read_bytes() != b.read_bytes()


def test_the_rl_table_is_one_table_a_row_per_method_a_column_per_task():
    """Its rows stay together under one header (a picture between them once cut the table after the first
    task), a missing run leaves its cell and the average empty, and the average is over the per-seed means."""
    from last_ros.rl.report import rl_table

    def curve(start, end):
        return [{"steps": 0, "success": start}, {"steps": 10_000, "success": end}]

    curves = {("BabyAI-Synth-v0", "last"): [curve(0.3, 0.5), curve(0.3, 0.7)],
              ("BabyAI-Synth-v0", "flat"): [curve(0.0, 0.1), curve(0.0, 0.0)],
              ("BabyAI-BossLevel-v0", "last"): [curve(0.2, 0.3), curve(0.2, 0.5)]}
    md = rl_table(curves)
    assert md[0] == "| method | Synth | Boss | avg |" and md[1] == "|---|---|---|---|"
    assert len(md) == 4 and all(line.startswith("| ") and line.count("|") == 5 for line in md[2:])
    last, flat = md[2].split(" | "), md[3].split(" | ")
    assert last[1].startswith("30 → 60 [") and last[2].startswith("20 → 40 [")
    assert last[3].startswith("50 [") and last[3] != "50 [50, 50] |"  # per seed: 0.4 and 0.6
    assert flat[1].startswith("0 → 5 [0, ") and flat[2] == "" and flat[3] == " |"


def test_the_reports_commit_is_dirty_for_code_not_for_the_report_itself(tmp_path):
    """last-experiment writes RESULTS.md twice (Table 1 before the variant study, then all): the second must
    not call the code uncommitted because of the first."""
    from last_ros.experiment.report import _commit

    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True,
                       capture_output=True)

    (tmp_path / "docs" / "results").mkdir(parents=True)
    report, picture, code = tmp_path / "docs" / "RESULTS.md", tmp_path / "docs" / "results" / "a.png", tmp_path / "x.py"
    for f in (report, picture, code):
        f.write_text("1")
    git("init", "-q"), git("add", "."), git("commit", "-qm", "one")
    report.write_text("2"), picture.write_text("2")
    assert not _commit((report, picture.parent), tmp_path).endswith("(with uncommitted changes)")
    code.write_text("2")
    assert _commit((report, picture.parent), tmp_path).endswith("(with uncommitted changes)")


def test_the_rl_band_aligns_seeds_that_evaluate_at_other_steps():
    """A seed evaluates after its rounds of episodes, so seeds differ in where and how often: the band is
    interpolated to a common grid and ends at every seed's final evaluation, the table's end of the budget
    (it once paired the seeds' i-th evaluations, so a seed's last one met another's second-last)."""
    from last_ros.rl.report import rl_band

    s0 = [{"steps": 0, "success": 0.4}, {"steps": 1500, "success": 0.2}, {"steps": 3000, "success": 0.6}]
    s1 = [{"steps": 0, "success": 0.2}, {"steps": 2500, "success": 0.4}]
    band = rl_band([s0, s1], every=1000, budget=2000)
    assert [round(b["steps"]) for b in band] == [0, 1000, 2750]
    assert [round(b["success"], 4) for b in band] == [0.3, round((0.4 - 0.2 / 1.5 + 0.2 + 0.2 / 2.5) / 2, 4), 0.5]
    assert all(b["low"] <= b["success"] <= b["high"] for b in band)


@pytest.mark.ros
def test_a_signal_stops_the_experiments_jobs_and_a_rerun_resumes(tmp_path):
    """`kill <last-experiment>` left its training jobs running on, unwatched."""
    import os
    import signal
    import subprocess as sp

    root = tmp_path / "x"
    cmd = ["last-experiment", "--quick", "--root", str(root), "--methods", "last", "--lambdas", "0.1", "--jobs", "1",
           "--results", str(tmp_path / "RESULTS.md")]
    proc = sp.Popen(cmd, stdout=sp.PIPE, stderr=sp.STDOUT, text=True)
    lines = []
    try:
        for line in proc.stdout:  # read until its first training job has started: the line names its pid
            lines.append(line)
            if "start train" in line:
                break
        job = int(line.rsplit("(pid ", 1)[1].rstrip(")\n"))
        jobs = sp.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        assert str(job) in jobs, "".join(lines)  # the child itself, not a line printed before it
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=90)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, "".join(lines) + out
    assert "interrupted: stopped train last-lam0.1-s0" in out and "the same command resumes" in out, out
    assert [pid for pid in jobs if os.path.exists(f"/proc/{pid}")] == []  # no job left running
    folders = list(root.glob("train/last-lam0.1-s0*"))
    assert len(folders) == 1 and not (folders[0] / "DONE").exists()  # stopped, not marked finished
