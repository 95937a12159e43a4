"""last-eval: through the nodes (two teams) and in-process give the same episodes; the table, the
per-episode rows and the pictures; bad input is a clear error that leaves nothing behind."""

import csv
import json
import os
import subprocess

import pytest

from conftest import EVAL_LEVEL, cli
from last_ros.agent import Checkpoint

PNG = b"\x89PNG\r\n\x1a\n"


def _rows(out):
    rows = [json.loads(line) for line in open(out / "episodes.jsonl")]
    return {(r["method"], r["level"], r["seed"]): r for r in rows}


@pytest.mark.ros
def test_graph_and_in_process_agree_and_write_the_report(checkpoints, tmp_path):
    base = ["last-eval", str(checkpoints["last"]), str(checkpoints["bc"].parent), "--levels",
            f"{EVAL_LEVEL},BabyAI-MiniBossLevel-v0", "--episodes", "3", "--max-steps", "40", "--sample",
            "--no-progress", "--videos", "1"]
    graph = subprocess.run(base + ["--workers", "2", "--out", str(tmp_path / "graph"), "--namespace", "view/e",
                                   "--render"],
                           capture_output=True, text=True, timeout=600)
    assert graph.returncode == 0, graph.stdout + graph.stderr[-3000:]
    local = cli(*base + ["--in-process", "--out", str(tmp_path / "local")])  # the same code, no new interpreter
    assert local.returncode == 0, local.stdout + local.stderr[-3000:]
    g, i = _rows(tmp_path / "graph"), _rows(tmp_path / "local")
    assert len(g) == 12 and g.keys() == i.keys()
    for key in g:  # sampled, yet the same: each episode's draws are seeded by its seed
        for field in ("actions", "skills", "betas", "success", "steps", "mission"):
            assert g[key][field] == i[key][field], (key, field)
    assert {m for m, _, _ in g} == {"last", "bc"}
    last = [r for k, r in g.items() if k[0] == "last"]
    assert all(r["skills_used"] and r["switches"] == sum(r["betas"][1:]) for r in last)
    seeds = {lv: sorted(s for m, level, s in g if level == lv and m == "bc") for lv in (EVAL_LEVEL,)}
    assert seeds[EVAL_LEVEL] == [480000, 480001, 480002]  # GoToLocal's own evaluation block
    out = tmp_path / "graph"
    table = (out / "table.md").read_text()
    assert "| **last** |" in table and "| **bc** |" in table and "GoToLocal" in table and "[" in table
    rows = list(csv.DictReader(open(out / "table.csv")))
    assert {r["model"] for r in rows} == {"last", "bc"} and {r["level"] for r in rows} >= {EVAL_LEVEL, "avg"}
    for name in ("success", "episode_last", "transitions_last", "episode_bc"):
        assert (out / f"{name}.png").read_bytes()[:8] == PNG
    assert sorted(p.name for p in (out / "bags").iterdir()) == ["bc", "last"]
    # one policy_node per worker played both checkpoints, BC's swapped in through its lifecycle; the skill
    # node, which BC has no use for, was left unconfigured
    assert not list((out / "bags" / "bc" / "logs").glob("*_node_*.log"))
    for worker in (0, 1):
        logs = {n: (out / "bags" / "last" / "logs" / f"{n}_w{worker}.log").read_text() for n in ("policy_node",
                                                                                               "skill_node")}
        loaded = [line for line in logs["policy_node"].splitlines() if "pi of " in line]
        assert len(loaded) == 2 and "(last," in loaded[0] and "(bc," in loaded[1], loaded
        assert logs["skill_node"].count("p of ") == 1 and "ignored: none" in logs["policy_node"], logs
    # --namespace: the teams ran in /view/e/w<i>, a name a viewer's layout can hold across runs
    from mcap.reader import make_reader

    for worker in (0, 1):
        (bag,) = (out / "bags" / "last" / f"w{worker}").glob("*.mcap")
        with open(bag, "rb") as f:
            summary = make_reader(f).get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert f"/view/e/w{worker}/observation" in topics and f"/view/e/w{worker}/skill" in topics, topics
        frames = sum(n for cid, n in summary.statistics.channel_message_counts.items()
                     if summary.channels[cid].topic.endswith("/image"))
        assert frames > 0  # --render: the frames went out, and the recorder kept its own
    assert "episodes   12 in" in graph.stdout and "through the nodes (2 worker(s))" in graph.stdout
    # --videos 1: the lowest seed of each level and checkpoint, whatever their outcome; through the
    # nodes replayed from the bags and checked against them, in-process from the episodes: the same films
    films = {m: sorted(p.name for p in (out / "videos" / m).iterdir()) for m in ("last", "bc")}
    assert films == {m: sorted(p.name for p in (tmp_path / "local" / "videos" / m).iterdir()) for m in films}
    for m, names in films.items():
        assert len(names) == 2 and all(n.endswith(".mp4") for n in names)
        assert sum("_seed480000_" in n or "_seed10000_" in n for n in names) == 2, names
        assert str(out / "videos" / m / names[0]) in graph.stdout  # the summary names them


@pytest.mark.slow
def test_paper_rows_stand_beside_ours_on_the_evaluation_levels(checkpoints, tmp_path):
    r = cli("last-eval", checkpoints["bc"], "--episodes", "1", "--max-steps", "5", "--in-process", "--out",
            tmp_path / "e", "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    table = (tmp_path / "e" / "table.md").read_text()
    assert "| LAST (paper) | 36 | 34 | 48 | 66 | 32 | 43 |" in table
    assert "| model | Boss | MiniBoss | Synth | SynthLoc | SynthSeq | avg |" in table
    seeds = sorted(json.loads(x)["seed"] for x in open(tmp_path / "e" / "episodes.jsonl"))
    assert seeds == [0, 10000, 20000, 30000, 40000]  # one seed block per level: no map shared by two levels


@pytest.mark.slow
def test_first_episode_gives_unused_episodes_and_checkpoints_a_paired_table(checkpoints, tmp_path):
    r = cli("last-eval", checkpoints["bc"], checkpoints["last"], "--levels", EVAL_LEVEL, "--episodes", "4",
            "--first-episode", "200", "--max-steps", "20", "--sample", "--in-process", "--out", tmp_path / "e",
            "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    rows = _rows(tmp_path / "e")
    assert sorted({s for _, _, s in rows}) == [480200, 480201, 480202, 480203]  # after the 200 every table uses
    won = {m: sum(r["success"] for k, r in rows.items() if k[0] == m) for m in ("bc", "last")}
    paired = (tmp_path / "e" / "paired.md").read_text()
    assert paired.startswith("| checkpoint - bc, paired | GoToLocal | avg |"), paired
    assert f"| last | {100 * (won['last'] - won['bc']) / 4:+.1f} [" in paired and paired in r.stdout
    assert "from its episode 200" in (tmp_path / "e" / "table.md").read_text()
    r = cli("last-eval", checkpoints["bc"], "--first-episode", "9999", "--episodes", "2", "--out", tmp_path / "f")
    assert r.returncode == 2 and "--first-episode 9999 --episodes 2" in r.stderr and not (tmp_path / "f").exists()


@pytest.mark.ros
def test_skill_probes_are_rows_of_the_table_in_process_only(checkpoints, tmp_path):
    base = ["last-eval", str(checkpoints["last"]), str(checkpoints["bc"]), "--levels", EVAL_LEVEL, "--episodes", "2",
            "--max-steps", "20", "--skills", "p,fixed,random,shuffled", "--no-progress"]
    r = cli(*base, "--in-process", "--out", tmp_path / "e")
    assert r.returncode == 0, r.stderr[-2000:]
    kept = Checkpoint(checkpoints["last"]).kept
    rows = _rows(tmp_path / "e")
    methods = {m for m, _, _ in rows}
    assert methods == {"last [p]", "last [random]", "last [shuffled]", "bc [no skills]"} | \
        {f"last [fixed {k}]" for k in kept}
    assert all(set(rows[k]["skills_used"]) == {int(k[0].split()[-1][:-1])} for k in rows if "fixed" in k[0])
    assert "| **last [random]** |" in (tmp_path / "e" / "table.md").read_text()
    probes = (tmp_path / "e" / "probes.md").read_text()
    for row in ("| last | p | ", "| last | random | ", "| last | shuffled | ", f"| last | fixed, best ({kept[0]}) | "):
        assert row in probes, probes
    assert "| last | random | " in r.stdout and probes.count("[+") + probes.count("[-") >= 3  # paired vs p
    r = cli(*base, "--out", tmp_path / "g")
    assert r.returncode == 2 and "--in-process" in r.stderr and not (tmp_path / "g").exists()
    r = cli(*base[:-3], "--skills", "p,often", "--in-process", "--out", tmp_path / "h")
    assert r.returncode == 2 and "'often'" in r.stderr and not (tmp_path / "h").exists()


@pytest.mark.slow
def test_bad_checkpoints_levels_and_folders_are_clear_errors(checkpoints, tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk")
    out = tmp_path / "out"
    r = cli("last-eval", checkpoints["last"], junk, "--out", out)
    assert r.returncode == 2 and f"{junk}: not a loadable checkpoint" in r.stderr and not out.exists()
    r = cli("last-eval", checkpoints["last"], "--levels", "BabyAI-BosLevel-v0", "--out", out)
    assert r.returncode == 2 and "unknown BabyAI level 'BabyAI-BosLevel-v0'" in r.stderr and not out.exists()
    r = cli("last-eval", checkpoints["last"], "--levels", "BabyAI-GoTo-v0,BabyAI-GoTo-v0", "--out", out)
    assert r.returncode == 2 and "BabyAI-GoTo-v0 given more than once" in r.stderr and not out.exists()
    r = cli("last-eval", checkpoints["last"], "--window", "-5", "--out", out)
    assert r.returncode == 2 and "--window -5: a number of steps" in r.stderr and "Traceback" not in r.stderr
    out.mkdir()
    (out / "keep").write_text("x")
    r = cli("last-eval", checkpoints["last"], "--out", out)
    assert r.returncode == 2 and "never overwritten" in r.stderr and (out / "keep").read_text() == "x"


@pytest.mark.ros
def test_a_signal_to_last_eval_stops_every_node_it_started(checkpoints, tmp_path):
    """`kill <last-eval>` left its recorder, skill_node, policy_node and env_bridge running with ppid 1."""
    import signal

    from conftest import wait_for

    out = tmp_path / "eval"
    proc = subprocess.Popen(["last-eval", str(checkpoints["last"]), "--levels", "BabyAI-MiniBossLevel-v0",
                             "--episodes", "200", "--max-steps", "60", "--no-progress", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        logs = out / "bags" / "last" / "logs"
        wait_for(lambda: any("recorded 1/" in p.read_text() for p in logs.glob("recorder_*.log")), 120,
                 "the first recorded episode")
        nodes = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        assert len(nodes) >= 4, nodes  # recorder, skill_node, policy_node, env_bridge (the manager may be done)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:  # a failed assertion above: stop it the way under test, then for sure
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    assert proc.returncode != 0 and "interrupted: closing the bags" in stderr, stderr[-2000:]
    left = [pid for pid in nodes if os.path.exists(f"/proc/{pid}")]
    assert left == [], left  # every node it started is gone, none left to ppid 1
