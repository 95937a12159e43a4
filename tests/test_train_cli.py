"""last-train end to end: checkpoints, logs, pictures, a real kill and resume, DDP with two processes."""

import csv
import os
import re
import signal
import subprocess
import sys

import pytest
import torch

from conftest import cli, wait_for
from last_ros.models.checkpoint import load_checkpoint

pytestmark = pytest.mark.slow  # last-train end to end: its own process where a kill or DDP needs one

FAST = ["--epochs", "3", "--batch-size", "4", "--K", "8", "--no-progress"]


def _weights(out):
    return load_checkpoint(out / "checkpoint.pt")["models"]


def test_last_train_writes_checkpoint_logs_and_pictures(segmented, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run(["last-train", str(segmented), "--out", str(out), *FAST[:-1]], capture_output=True, text=True,
                       timeout=300)  # progress shown: stderr is not a terminal
    assert r.returncode == 0, r.stderr[-2000:]
    assert "accuracy   actions under q" in r.stdout and "skills " in r.stdout
    assert re.search(r"method     last, 3 of its 3 epochs in \d+ s this run", r.stdout), r.stdout
    # progress off a terminal: whole lines, never a carriage-return bar
    assert "\r" not in r.stderr and re.search(r"epoch 1/3: \d+/\d+ batch \(100%\)", r.stderr), r.stderr
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [int(x["epoch"]) for x in rows] == [1, 2, 3]
    assert {"nll", "kl_beta", "kl_k", "mdl", "acc_q", "acc_p", "segments", "segments_initial", "skills_used"} <= set(rows[0])
    for png in ("curves.png", "skills.png", "skill_actions.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    assert "in the initial segmentation (rules)" in r.stdout  # named, not called the LLM's
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    tags = set(events.Tags()["scalars"])  # each says whether it is a training loss or a validation measurement
    assert {"train/nll", "train/kl_beta", "val/acc_q", "val/segments_initial", "run/seconds"} <= tags, tags
    assert all(t.split("/")[0] in ("train", "val", "run") for t in tags), tags
    state = load_checkpoint(out / "checkpoint.pt")
    assert state["epoch"] == 3 and state["kept_skills"] and state["vocab"]["strings"]
    assert state["provenance"]["segmentation"] == "rules" and state["provenance"]["train_episodes"]
    # each kept skill named in the checkpoint (captions need no training data: issue 40, point 6)
    from last_ros.tvi.library import skill_labels, skill_library

    assert state["skill_labels"] == skill_labels(skill_library(out, [segmented])) and \
        sorted(state["skill_labels"]) == sorted(state["kept_skills"])
    assert "names      " in r.stdout and "stored in the checkpoint" in r.stdout, r.stdout


def test_killed_run_resumes_to_the_uninterrupted_result(segmented, tmp_path):
    """Killed during its first checkpoint write, then after its first epoch, a run resumes bit for bit, even
    where the rerun's environment gives it another number of CPU threads."""
    cmd = ["last-train", str(segmented), *FAST[:-1]]
    one = {**os.environ, "OMP_NUM_THREADS": "1"}  # as torchrun and last-experiment's jobs set it
    whole = subprocess.run(cmd + ["--out", str(tmp_path / "whole"), "--no-progress"], capture_output=True, text=True,
                           timeout=300, env=one)  # a process: on one thread whatever the caller's OMP_NUM_THREADS
    assert whole.returncode == 0, whole.stderr[-2000:]
    cut = tmp_path / "cut"
    # First a kill -9 while the first checkpoint is being written: the rerun starts over from nothing.
    proc = subprocess.Popen(cmd + ["--out", str(cut), "--no-progress"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=one)
    try:
        wait_for(lambda: any(cut.glob(".checkpoint.pt.*.tmp")) or proc.poll() is not None, 120, "the first write",
                 interval=0.0005)
        assert proc.poll() is None, "the run ended before its first checkpoint write was seen"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert not (cut / "checkpoint.pt").exists() and list(cut.glob(".checkpoint.pt.*.tmp"))  # killed mid-write
    # Then a kill -9 after the first epoch's checkpoint.
    proc = subprocess.Popen(cmd + ["--out", str(cut), "--epochs", "40", "--no-progress"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=one)
    lines = []
    try:
        for line in proc.stdout:  # wait for the first epoch's checkpoint, then kill -9
            lines.append(line)
            if line.startswith("epoch 1 "):
                break
        wait_for(lambda: (cut / "checkpoint.pt").exists(), 30, "the first checkpoint")
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert load_checkpoint(cut / "checkpoint.pt")["epoch"] in (1, 2)
    assert not list(cut.glob(".*.tmp"))  # the killed writer's leftover, removed by the next holder of the folder
    two = {**os.environ, "OMP_NUM_THREADS": "2"}
    again = subprocess.run(cmd + ["--out", str(cut), "--no-progress"], capture_output=True, text=True, timeout=300,
                           env=two)
    assert again.returncode == 0 and "resuming" in again.stdout + again.stderr
    assert "resuming on 1 CPU thread(s) as the run began, not this environment's 2" in again.stdout
    a, b = _weights(tmp_path / "whole"), _weights(cut)
    assert all(torch.equal(a[n], b[n]) for n in a)


def test_ctrl_c_says_what_was_kept_and_how_to_resume(segmented, tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(["last-train", str(segmented), "--out", str(out), *FAST[:-1], "--epochs", "200",
                             "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.startswith("epoch 1 "):
                break
        wait_for(lambda: (out / "checkpoint.pt").exists(), 30, "the first checkpoint")
        # a second last-train on the same --out while this one runs: refused, naming the holder
        second = cli("last-train", segmented, "--out", out, *FAST)
        assert second.returncode == 2 and second.stderr.strip() == (
            f"last-train: {out}: in use by last-train (pid {proc.pid}); wait for it to end, or use another --out"
        ), second.stderr
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=60)[1]
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130 and "Traceback" not in err, err[-2000:]
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.tmp"))
    assert re.search(rf"last-train: interrupted; {out}/checkpoint.pt holds epoch \d+ of 200; the same command resumes",
                     err), err


def test_ddp_with_two_cpu_processes_matches_one(segmented, tmp_path):
    args = [str(segmented), "--epochs", "2", "--batch-size", "6", "--K", "8", "--no-progress"]
    one = cli("last-train", *args, "--out", tmp_path / "one")
    assert one.returncode == 0, one.stderr[-2000:]
    # TMPDIR: torchrun's agent makes a torchelastic_* log folder there and leaves it behind
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "-m",
                          "last_ros.cli.train", *args, "--out", str(tmp_path / "two")], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "TMPDIR": str(tmp_path)})
    assert two.returncode == 0, two.stderr[-3000:]
    rows = lambda d: list(csv.DictReader(open(tmp_path / d / "metrics.csv")))  # noqa: E731
    for a, b in zip(rows("one"), rows("two")):
        assert abs(float(a["nll"]) - float(b["nll"])) < 0.05 * float(a["nll"]), (a, b)


def test_every_method_trains_under_ddp_and_a_resumed_ddp_run_matches_an_uninterrupted_one(segmented, tmp_path):
    from last_ros.models import methods

    tests = os.path.dirname(__file__)
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
                        os.path.join(tests, "ddp_worker.py"), str(segmented), str(tmp_path)], capture_output=True,
                       text=True, timeout=600, env={**os.environ, "TMPDIR": str(tmp_path), "PYTHONPATH": tests +
                                                    os.pathsep + os.environ.get("PYTHONPATH", "")})
    assert r.returncode == 0, r.stderr[-4000:]
    for name in methods.METHODS:
        (row,) = list(csv.DictReader(open(tmp_path / name / "metrics.csv")))
        assert float(row["nll"]) > 0, name
        assert load_checkpoint(tmp_path / name / "checkpoint.pt")["epoch"] == 1
    state = load_checkpoint(tmp_path / "cut" / "checkpoint.pt")
    assert len(state["rng"]) == 2  # one generator per rank
    a, b = _weights(tmp_path / "whole"), _weights(tmp_path / "cut")
    assert all(torch.equal(a[n], b[n]) for n in a)


def test_unsegmented_bags_and_bad_devices_are_clear_errors(demo_bag, tmp_path):
    import shutil

    rec = tmp_path / "rec4"  # two bags: the advice names the folder given, not the first bag's (issue 40, 7)
    for w in ("w0", "w1"):
        shutil.copytree(demo_bag, rec / w)
    r = cli("last-train", rec, "--out", tmp_path / "x", "--no-progress")
    assert r.returncode == 2 and "segmentation/rules.jsonl: missing; run `last-segment " f"{rec}`, then this again" \
        in r.stderr, r.stderr
    r = cli("last-train", rec, "--segmentation", "llm", "--out", tmp_path / "y", "--no-progress")
    assert r.returncode == 2 and f"run `last-segment {rec} --backend llm`" in r.stderr, r.stderr
    r = cli("last-train", tmp_path / "nope", "--out", tmp_path / "z", "--no-progress")
    assert r.returncode == 2 and f"{tmp_path / 'nope'}: no such bag" in r.stderr, r.stderr
    # inputs are checked before anything is written: no --out left holding only its .lock (issue 40, point 4)
    assert not any((tmp_path / o).exists() for o in "xyz")
    if not torch.cuda.is_available():
        r = cli("last-train", demo_bag, "--device", "cuda")
        assert r.returncode == 2 and "CUDA is not available" in r.stderr


def test_impossible_settings_are_one_line_errors(segmented, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for flags, says in [(["--epochs", "-3"], "--epochs -3: must be >= 1"), (["--batch-size", "-4"], "--batch-size -4"),
                        (["--max-episodes", "-2"], "--max-episodes -2: must be >= 0"), (["--K", "0"], "--K 0"),
                        (["--out", str(afile)], f"--out {afile}: a file, not a folder"),
                        (["--snapshots", "5", "--epochs", "2"], "--snapshots [5]"),
                        (["--lambda", "inf"], "--lambda inf: must be a finite number"),
                        (["--lr", "nan"], "--lr nan: must be a finite number"),
                        (["--beta-logit-scale", "nan"], "--beta-logit-scale nan: must be a finite number"),
                        (["--K", "100000000"], "--K 100000000: must be <= 10000"),
                        (["--device", "tpu"], "--device tpu: not a torch device")]:
        out = ["--out", str(tmp_path / "o")] if "--out" not in flags else []
        r = cli("last-train", segmented, *out, *flags)
        assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, (flags, r.stderr[-500:])
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_loss_that_goes_non_finite_stops_the_training_naming_the_epoch(segmented, tmp_path):
    r = cli("last-train", segmented, "--out", tmp_path / "o", *FAST, "--lr", "1e30")  # the weights blow up
    assert r.returncode == 2 and re.search(r"last-train: epoch \d+: .* \(not finite\) at batch \d+ of \d+; training "
                                           r"stopped, (the last checkpoint kept|nothing saved)", r.stderr), r.stderr
    assert not (tmp_path / "o" / "checkpoint.pt").exists() or all(
        torch.isfinite(w).all() for w in _weights(tmp_path / "o").values() if w.is_floating_point())


def test_a_checkpoint_that_cannot_be_written_is_one_line_and_leaves_the_last_one_whole(segmented, tmp_path):
    """A full disk, as a file-size limit makes it (the checkpoint fits under the first limit, not the
    second): one line naming the file and its reason, the earlier checkpoint untouched, no temporary file."""
    import resource

    out = tmp_path / "run"
    assert cli("last-train", segmented, "--out", out, *FAST[:1], "1", *FAST[2:]).returncode == 0
    before = (out / "checkpoint.pt").read_bytes()
    limit = len(before) // 2

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = subprocess.run(["last-train", str(segmented), "--out", str(out), *FAST], capture_output=True, text=True,
                       timeout=300, preexec_fn=small_files)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert re.fullmatch(rf"last-train: {out}/checkpoint.pt: not written \(File too large\); \d+ MiB free on its "
                        r"disk\n", r.stderr), r.stderr
    assert (out / "checkpoint.pt").read_bytes() == before  # epoch 1's, whole
    assert sorted(p.name for p in out.iterdir() if p.name.endswith(".tmp")) == []


def test_a_checkpoint_resumes_only_under_its_own_settings_and_data(segmented, tmp_path):
    out = tmp_path / "run"
    base = ["last-train", segmented, "--out", out, *FAST]
    assert cli(*base).returncode == 0
    before = _weights(out)
    for change, says in [(["--lr", "0.01"], "lr 0.0003 there, 0.01 now"), (["--seed", "3"], "seed 0 there, 3 now"),
                         (["--K", "12"], "K 8 there, 12 now"), (["--size", "paper"], "size 'default' there"),
                         (["--max-episodes", "4"], "data: ")]:
        r = cli(*base, *change)
        assert r.returncode == 2 and says in r.stderr and "--no-resume" in r.stderr, (change, r.stderr[-800:])
        assert "Traceback" not in r.stderr
    after = _weights(out)  # once: a load per tensor compared took 36 s
    assert all(torch.equal(before[n], after[n]) for n in before)  # nothing was touched
    # the same settings resume (here: finished, so nothing more to do), wherever the data is read from
    moved = tmp_path / "moved"
    import shutil
    shutil.copytree(segmented, moved)
    r = cli("last-train", moved, "--out", out, *FAST)
    assert r.returncode == 0, r.stderr[-1000:]
    assert "nothing to train: the checkpoint already holds all 3 epochs" in r.stdout, r.stdout
    # a finished run extends, its first 3 epochs untouched: re-planned over 5 where its schedules agree (then
    # it is the 5-epoch run), else past them at their final values (a warm-up of half the epochs: 2 of 3, 3 of 5)
    for warmup, span in (("0.0", 5), ("0.5", 3)):
        short, longer = tmp_path / f"short{warmup}", tmp_path / f"longer{warmup}"
        assert cli("last-train", segmented, "--out", short, *FAST, "--warmup", warmup).returncode == 0
        shutil.copytree(short, longer)
        r = cli("last-train", segmented, "--out", longer, *FAST[:1], "5", *FAST[2:], "--warmup", warmup)
        assert r.returncode == 0 and "resuming" in r.stdout and "2 of its 5 epochs in" in r.stdout, r.stderr[-800:]
        state = load_checkpoint(longer / "checkpoint.pt")
        assert state["epoch"] == 5 and state["schedule_epochs"] == span and len(state["history"]) == 5
        assert state["history"][:3] == load_checkpoint(short / "checkpoint.pt")["history"][:3]
    # another recording laid out the same way (one bag folder, the same episode ids), of other seeds: its
    # content differs, and the resume is refused before any of it is read into the model
    from conftest import segment
    from synthetic import SEED, write_bag

    other = segment(write_bag(tmp_path / "other" / "bag", seed=SEED + 500), ("rules",))
    r = cli("last-train", other, "--out", out, *FAST)
    assert r.returncode == 2 and "data: the same bag layout and episode ids, but other episodes in them (train and " \
        "val: level, seed, actions or segmentation differ)" in r.stderr, r.stderr[-800:]
    assert "Traceback" not in r.stderr
    # the same recording with one cell of one grid changed in place (the actions, and so the segmentation,
    # the same): before, it resumed at rc 0

    def one_cell(kind, msg):
        if kind == "observation" and (msg["episode_id"], msg["step"]) == (1, 2):
            msg["image"] = [(msg["image"][0] + 1) % 11, *msg["image"][1:]]
        return msg
    edited = segment(write_bag(tmp_path / "edited" / "bag", edit=one_cell), ("rules", "expert"))
    r = cli("last-train", edited, "--out", out, *FAST)
    assert r.returncode == 2 and "data: the same episodes, but what they saw differs (" in r.stderr, \
        r.stderr[-800:]
    # a checkpoint from before a setting existed ran at its default: it resumes, and only at that default
    from last_ros.models.checkpoint import save_checkpoint
    state = load_checkpoint(out / "checkpoint.pt")
    del state["config"]["tau_final"]
    save_checkpoint(out / "checkpoint.pt", state)
    r = cli(*base)
    assert r.returncode == 0, r.stderr[-1000:]
    r = cli(*base, "--tau-final", "0.5")
    assert r.returncode == 2 and "tau_final 0.0 there, 0.5 now" in r.stderr, r.stderr[-800:]


def test_the_papers_model_size_trains_and_its_checkpoint_runs(segmented, tmp_path):
    """--size paper (App. C's 256/512-d, 3 layers, 8 heads): what last-experiment --size paper trains."""
    from last_ros.agent.hierarchy import Checkpoint

    out = tmp_path / "paper"
    r = cli("last-train", segmented, "--out", out, "--size", "paper", "--epochs", "1", "--batch-size", "4", "--K", "8",
            "--max-episodes", "6", "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    state = load_checkpoint(out / "checkpoint.pt")
    assert state["config"]["size"] == "paper"
    assert (state["model_config"]["d_model"], state["model_config"]["n_layers"], state["model_config"]["n_heads"]) \
        == (512, 3, 8)
    assert Checkpoint(out / "checkpoint.pt").high_level() is not None  # the test-time hierarchy loads it


def test_a_skill_library_reads_the_segmentation_its_run_trained_with(segmented, tmp_path):
    """last-expert-subgoals trains q on the expert's subgoals: its library decodes under them (under the
    LLM's pieces q would read boundaries and g it never saw), and says so."""
    from last_ros.tvi.library import library_markdown, skill_library

    out = tmp_path / "run"
    r = cli("last-train", segmented, "--out", out, "--method", "last-expert-subgoals", *FAST[2:], "--epochs", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    lib = skill_library(out / "checkpoint.pt", segmented)
    assert lib["segmentation"] == "expert" and lib == skill_library(out / "checkpoint.pt", segmented, "expert")
    assert "annotations of the `expert` segmentation" in library_markdown(lib)


def test_a_level_and_seed_recorded_twice_is_refused_naming_them(segmented, tmp_path):
    """Two sittings of one recording at once (or a folder copied into another) gave episodes twice, and
    last-train took them: each weighed double, and could land in training and validation both."""
    import shutil

    both = tmp_path / "both"
    for name in ("a", "b"):
        shutil.copytree(segmented, both / name)
    r = cli("last-train", both, "--out", tmp_path / "o", *FAST)
    assert r.returncode == 2 and "6 level and seed pair(s) recorded more than once: " in r.stderr, r.stderr[-1000:]
    assert f"{both / 'a'}/" in r.stderr and f"{both / 'b'}/" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o" / "checkpoint.pt").exists()
