"""last-record: workers side by side in their own namespaces, disjoint seeds, a summary."""

import subprocess

import pytest

from conftest import SEED
from last_ros.data import load_trajectories
from last_ros.envs import demonstrate

pytestmark = pytest.mark.ros  # records through the nodes


def test_two_workers_record_disjoint_seeds_and_summarise(tmp_path):
    out = tmp_path / "demos"
    levels = ["BabyAI-GoToLocal-v0", "BabyAI-PickupLoc-v0"]
    r = subprocess.run(["last-record", "--levels", ",".join(levels), "--episodes", "3", "--workers", "2",
                        "--out", str(out)], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    # progress off a terminal: whole lines, never a carriage-return bar
    assert "\r" not in r.stderr and "recording: 6/6 ep (100%)" in r.stderr, r.stderr
    assert sorted(p.name for p in out.iterdir()) == [".lock", "logs", "record.json", "w0", "w1"]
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
    # each bag opens in the layout beside it: a demonstration has no frames, skills or terminations, so the
    # layout names none of them (it named them all, as an evaluation's does)
    from conftest import foxglove_reads

    for w in ("w0", "w1"):
        layout = (out / w / "foxglove_layout.json").read_text()
        assert f"/{w}/action.action" in layout
        assert "imageTopic" not in layout and "/skill" not in layout and "/termination" not in layout, layout
        foxglove_reads(next((out / w).glob("*.mcap")), out / w / "foxglove_layout.json")

    # each bag is held to its bridge's own account, also when a later sitting resumes the folder: one that
    # differs from it (here the account is made to differ, as a bag edited in place would) is not resumed
    account = out / "logs" / "w1.account.jsonl"
    told = account.read_text()
    assert len(told.splitlines()) == 2
    account.write_text(told.replace('"actions": [', '"actions": [6, ', 1))
    cmd = ["last-record", "--levels", ",".join(levels), "--episodes", "3", "--workers", "2", "--out", str(out)]
    changed = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert changed.returncode == 2 and "1 recorded episode(s) disagree with their bridge's own account" in \
        changed.stderr and "w1: episode 0" in changed.stderr and "It is not resumed" in changed.stderr, \
        changed.stderr
    account.write_text(told)
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=60).returncode == 0

    # a top-up: more episodes per level and one more level, in bags of the sitting's own; what is there is
    # what one run of the larger command records (each worker's next seeds; the new level from the first)
    more = levels + ["BabyAI-PutNextLocal-v0"]
    bigger = ["last-record", "--levels", ",".join(more), "--episodes", "4", "--workers", "2", "--out", str(out),
              "--no-progress"]
    up = subprocess.run(bigger, capture_output=True, text=True, timeout=180)
    assert up.returncode == 0, up.stdout + up.stderr
    assert f"topping up {out}: 6 of the 12 episodes recorded by earlier sittings, 6 to go" in up.stderr, up.stderr
    assert "episodes   12 complete" in up.stdout, up.stdout
    trajs = load_trajectories(out)
    assert sorted((t.provenance.level, t.provenance.seed) for t in trajs) == sorted(
        (lv, SEED + i) for lv in more for i in range(4))
    for t in trajs:
        w = t.provenance.bag.split("/")[-2]
        assert w.split("-")[0] == f"w{(t.provenance.seed - SEED) % 2}", (w, t.provenance.seed)
        assert w in ("w0", "w1") or t.provenance.level == more[2] or t.provenance.seed == SEED + 3, w
    assert sorted(p.name for p in out.iterdir() if p.name.startswith("w")) == ["w0", "w0-2", "w1", "w1-2"]
    again = subprocess.run(bigger, capture_output=True, text=True, timeout=60)  # the top-up is what resumes now
    assert again.returncode == 0 and "its 12 episodes are all there" in again.stdout, again.stdout + again.stderr
    # without --levels, the recording's own (not the 82 training levels)
    again = subprocess.run(["last-record", "--episodes", "4", "--workers", "2", "--out", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "its 12 episodes are all there" in again.stdout, again.stdout + again.stderr
    for fewer, says in ((cmd, "levels BabyAI-PutNextLocal-v0, more than asked now"),
                        (bigger[:4] + ["3"] + bigger[5:], "4 episodes per level, more than asked now"),
                        (bigger[:6] + ["1"] + bigger[7:], "workers 2 there, 1 now")):
        r = subprocess.run(fewer, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and says in r.stderr, (fewer, r.stderr)

    again = subprocess.run(["last-record", "--levels", levels[0], "--episodes", "1", "--out", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "holds a recording made with other settings" in again.stderr, again.stderr
    assert len(load_trajectories(out)) == 12
    (out / "record.json").unlink()  # a folder with no record of what it was asked for is never written into
    again = subprocess.run(["last-record", "--levels", levels[0], "--episodes", "1", "--out", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "never overwritten" in again.stderr, again.stderr


def test_a_killed_recording_leaves_no_node_playing_and_resumes_to_exactly_what_was_asked(tmp_path):
    """kill -9 of last-record left its nodes recording on, and a resume right after recorded 77 episodes for
    60 asked (17 level and seed pairs twice); two sittings at once recorded 216 for 120."""
    import os

    from conftest import wait_for

    out = tmp_path / "demos"
    args = ["last-record", "--levels", "BabyAI-MiniBossLevel-v0", "--episodes", "200", "--workers", "1",
            "--out", str(out), "--no-progress"]
    first = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: any("recorded 3/" in p.read_text() for p in (out / "logs").glob("recorder_*.log")), 120,
                 "three recorded episodes")
        nodes = subprocess.run(["pgrep", "-P", str(first.pid)], capture_output=True, text=True).stdout.split()
        assert len(nodes) == 2, nodes  # its recorder and bridge
        second = subprocess.run(args, capture_output=True, text=True, timeout=60)
        assert second.returncode == 2 and f"{out}: in use by last-record (pid {first.pid})" in second.stderr, \
            second.stderr
        first.kill()
        first.wait(30)
        wait_for(lambda: not any(os.path.exists(f"/proc/{pid}") for pid in nodes), 30, "its nodes to stop")
    finally:
        if first.poll() is None:
            first.kill()
    again = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    pairs = [(t.provenance.level, t.provenance.seed) for t in load_trajectories(out)]
    assert len(pairs) == 200 and len(set(pairs)) == 200


def test_bad_flags_leave_nothing_and_a_run_that_recorded_nothing_does_not_block_the_next(tmp_path):
    out = tmp_path / "demos"
    r = subprocess.run(["last-record", "--levels", "BabyAI-GoToLocal-v0", "--episodes", "1", "--expert-budget", "-1",
                        "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--expert-budget -1" in r.stderr and not out.exists()
    (out / "logs").mkdir(parents=True)  # what a run whose nodes failed to start leaves: its logs only
    r = subprocess.run(["last-record", "--levels", "BabyAI-GoToLocal-v0", "--episodes", "1", "--out", str(out),
                        "--no-progress"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(load_trajectories(out)) == 1
    (out / "record.json").write_text("{cut")  # a settings file that is not one: named, nothing recorded over it
    r = subprocess.run(["last-record", "--episodes", "2", "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"{out / 'record.json'}: not a record.json of last-record" in r.stderr, r.stderr
    assert len(load_trajectories(out)) == 1


def test_a_full_disk_stops_the_recording_in_one_line_and_keeps_what_was_flushed(tmp_path):
    """A file-size limit (as a full disk does) cuts the bag mid-run: the recorder says so in one line naming
    the file and the free space, every episode flushed before it reads back, and the run exits 1."""
    import re
    import resource

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (40_000, 40_000))  # about 45 short episodes

    out = tmp_path / "demos"
    # far more episodes than fit, so that the bridge is still playing when the recorder's failure is seen (with
    # 80, under the suite's load the bridge once finished first, and nothing was left to stop)
    r = subprocess.run(["last-record", "--levels", "BabyAI-GoToLocal-v0", "--episodes", "400", "--workers", "1",
                        "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=120,
                       preexec_fn=small_files)
    assert r.returncode == 1 and "Traceback" not in r.stderr + r.stdout, r.stderr[-3000:]
    m = re.search(rf"recorder exited with status 1, and its bridge was stopped\n\[ERROR\] .*{out}/w0/w0_0.mcap: "
                  r"cannot write \(File too large; \d+ MiB free on its disk\): recording stopped; at least the (\d+) "
                  r"episode\(s\) flushed before stay readable", r.stderr)
    assert m, r.stderr
    flushed = int(m.group(1))
    from last_ros.data import DamagedBagWarning

    with pytest.warns(DamagedBagWarning, match="unreadable from byte 40000"):  # cut where the limit fell
        readable = len(load_trajectories(out))  # the chunk of the write that failed may have landed whole
        assert 10 < flushed < 80 and flushed <= readable <= flushed + 1, (flushed, readable)
    assert f"episodes   {readable} complete" in r.stdout and f"damaged    {out}/w0/w0_0.mcap: damaged bag" in r.stdout
    assert f"last-record: recorded {readable} of the 400 episodes asked for" in r.stderr


def test_recording_an_evaluation_level_warns(tmp_path):
    r = subprocess.run(["last-record", "--levels", "BabyAI-SynthLoc-v0", "--episodes", "1", "--out",
                        str(tmp_path / "d"), "--no-progress"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "BabyAI-SynthLoc-v0 is held out for zero-shot evaluation" in r.stderr


def _start_recording(out):
    from conftest import wait_for

    proc = subprocess.Popen(["last-record", "--levels", "BabyAI-BossLevel-v0", "--episodes", "200", "--out", str(out),
                             "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / "logs" / "recorder_w0.log"
    wait_for(lambda: log.exists() and "recorded 3/" in log.read_text(), 120, "three recorded episodes")
    return proc


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_a_service_managers_signal_ends_the_run_like_ctrl_c(tmp_path, sig):
    import signal

    out = tmp_path / "demos"
    proc = _start_recording(out)
    proc.send_signal(getattr(signal, sig))
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "interrupted: closing the bags" in stderr, stderr
    assert "episodes   " in stdout and "of the 200 episodes asked for" in stderr  # the summary, and the shortfall
    assert "bag closed" in (out / "logs" / "recorder_w0.log").read_text()
    assert "finished:" not in (out / "logs" / "env_bridge_w0.log").read_text()  # stopped, not left to play on
    left = subprocess.run(["pgrep", "-f", f"--ros-args .*{out}"], capture_output=True, text=True).stdout.split()
    assert left == []  # no child runs on unwatched
    assert 3 <= len(load_trajectories(out)) < 200


def test_an_interrupted_recording_resumes_to_what_one_uninterrupted_run_records(tmp_path):
    """Ctrl-C, then the same command: the earlier bags stay as they are, each worker goes on after the last
    seed it recorded of each level, and all sittings together hold exactly the run's plan."""
    import signal

    from conftest import wait_for

    out = tmp_path / "demos"
    levels = ["BabyAI-GoToLocal-v0", "BabyAI-PickupLoc-v0"]
    cmd = ["last-record", "--levels", ",".join(levels), "--episodes", "150", "--workers", "2", "--out", str(out),
           "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / "logs" / "recorder_w1.log"
    wait_for(lambda: log.exists() and "recorded 5/" in log.read_text(), 120, "five recorded episodes")
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    first = {t.key: t.actions.tolist() for t in load_trajectories(out)}
    assert proc.returncode == 130 and 5 <= len(first) < 300, (proc.returncode, len(first))
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"resuming {out}: {len(first)} of the 300 episodes recorded by earlier sittings" in again.stderr
    trajs = load_trajectories(out)
    assert {t.key: t.actions.tolist() for t in trajs if t.key in first} == first  # the first sitting's, untouched
    assert sorted((t.provenance.level, t.provenance.seed) for t in trajs) == sorted(
        (lv, s) for lv in levels for s in range(SEED, SEED + 150))
    assert all(t.actions.tolist() == demonstrate(t.provenance.level, t.provenance.seed)[1] for t in trajs[::7])
    assert f"this run   {300 - len(first)} episode(s) in" in again.stdout and "episodes   300 complete" in again.stdout
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "nothing to record: the 300 episodes were recorded" in done.stdout, done.stderr
    other = subprocess.run(cmd[:-4] + ["1", "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert other.returncode == 2 and "made with other settings (workers 2 there, 1 now)" in other.stderr, other.stderr
    assert len(load_trajectories(out)) == 300


def test_a_recorder_stopped_on_its_own_makes_the_run_fail(tmp_path):
    import os
    import signal

    out = tmp_path / "demos"
    proc = _start_recording(out)
    pids = subprocess.run(["pgrep", "-f", f"recorder --ros-args .*{out}"], capture_output=True, text=True).stdout.split()
    assert len(pids) == 1
    os.kill(int(pids[0]), signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=90)
    assert proc.returncode != 0 and "of the 200 episodes asked for" in stderr, (proc.returncode, stderr[-1500:])
    assert 3 <= len(load_trajectories(out)) < 200


def test_two_runs_on_one_ros_graph_keep_to_their_own_episodes(tmp_path):
    """Both used /w0 and each bag held the other's episodes; now each run has its namespace and id."""
    runs = {"a": ("BabyAI-GoToLocal-v0", 4), "b": ("BabyAI-PutNextLocal-v0", 30)}
    procs = {k: subprocess.Popen(["last-record", "--levels", lv, "--episodes", str(n), "--out", str(tmp_path / k),
                                  "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k, (lv, n) in runs.items()}
    for k, proc in procs.items():
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-2000:]
    for k, (lv, n) in runs.items():
        trajs = load_trajectories(tmp_path / k)
        assert {t.provenance.level for t in trajs} == {lv} and len(trajs) == n
        assert len({t.key for t in trajs}) == n and sorted(t.provenance.seed for t in trajs) == list(range(SEED, SEED + n))
