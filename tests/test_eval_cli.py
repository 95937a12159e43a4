"""last-eval: through the nodes (two teams) and in-process give the same episodes; the table, the
per-episode rows and the pictures; bad input is a clear error that leaves nothing behind; two evaluations on
one graph keep to their own runs."""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import EVAL_LEVEL, ROOT, cli, foxglove_reads, spinning, wait_for
from last_ros.agent import Checkpoint
from last_ros.data import load_trajectories
from last_ros.envs.levels import eval_seeds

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
    # each graph row names its bag and the recorder's episode id there, for last-video --episodes (issue 40, 6)
    for r in g.values():
        traj = next(t for t in load_trajectories(r["bag"]) if t.provenance.episode_id == r["episode_id"])
        assert (traj.provenance.level, traj.provenance.seed) == (r["level"], r["seed"])
    assert all(r["episode_id"] == -1 and r["bag"] == "" for r in i.values())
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
    # every bag opens in the Foxglove layout written beside it: each topic a panel names is one of the bag's,
    # with messages (the frames too, under --render); before, the layout named /e0/* whatever the bag held
    from mcap.reader import make_reader

    for layout in (out / "bags").glob("*/w*/foxglove_layout.json"):
        (mcap,) = layout.parent.glob("*.mcap")
        with open(mcap, "rb") as f:
            summary = make_reader(f).get_summary()
        counts = {c.topic: summary.statistics.channel_message_counts.get(c.id, 0) for c in summary.channels.values()}
        text = layout.read_text()
        named = {v for v in re.findall(r'"(/[^"]+?)(?:\.[a-z_]+)?"', text) if v.rsplit("/", 1)[-1] in
                 ("image", "skill", "termination", "action", "mission", "observation")}
        # BC has no skill node: its layout names no skill or termination panel path, which would stay empty
        kinds = {t.rsplit("/", 1)[-1] for t in named}
        assert ({"skill", "termination"} <= kinds) == (layout.parent.parent.name != "bc"), (layout, kinds)
        assert "image" in kinds and all(counts.get(t, 0) > 0 for t in named), (layout, named, counts)
        assert "/e0/" not in text
        foxglove_reads(mcap, layout)  # and as Foxglove's own readers see them
    assert len(list((out / "bags").glob("*/w*/foxglove_layout.json"))) == 4  # two checkpoints, two workers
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


@pytest.mark.ros
def test_window_reaches_the_nodes_as_it_does_the_in_process_agent(checkpoints, tmp_path):
    """--window through the nodes was ignored without a word: the graph played the checkpoint's own span."""
    base = ["last-eval", str(checkpoints["last"]), "--levels", "BabyAI-MiniBossLevel-v0", "--episodes", "2",
            "--max-steps", "40", "--no-progress"]
    graph = subprocess.run(base + ["--window", "1", "--out", str(tmp_path / "graph")], capture_output=True, text=True,
                           timeout=300)
    assert graph.returncode == 0, graph.stderr[-3000:]
    cli(*base, "--window", "1", "--in-process", "--out", tmp_path / "local", check=True)
    cli(*base, "--in-process", "--out", tmp_path / "own", check=True)
    g, i, own = (_rows(tmp_path / d) for d in ("graph", "local", "own"))
    assert [r["actions"] for r in g.values()] == [r["actions"] for r in i.values()]
    assert [r["actions"] for r in i.values()] != [r["actions"] for r in own.values()]  # the span matters here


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
    # in two processes (each checkpoint's episodes dealt out between them): the same sampled episodes
    r = cli("last-eval", checkpoints["bc"], checkpoints["last"], "--levels", EVAL_LEVEL, "--episodes", "4",
            "--first-episode", "200", "--max-steps", "20", "--sample", "--in-process", "--workers", "2", "--out",
            tmp_path / "e2", "--no-progress")
    assert r.returncode == 0 and "in-process (2 processes)" in r.stdout, r.stderr[-2000:]
    assert _rows(tmp_path / "e2") == rows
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
    r = cli(*base[:-3], "--min-skill-steps", "3", "--out", tmp_path / "i")  # skill_node decides as p does
    assert r.returncode == 2 and "--min-skill-steps: in-process only" in r.stderr and not (tmp_path / "i").exists()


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


def _eval_under_way(checkpoint, out, *more):
    """A last-eval of many short MiniBoss episodes through the nodes (`more`: its other arguments), once its
    first episode is recorded: (the process, the pids of the nodes it started)."""
    proc = subprocess.Popen(["last-eval", str(checkpoint), "--levels", "BabyAI-MiniBossLevel-v0",
                             "--episodes", "200", "--max-steps", "60", "--no-progress", "--out", str(out), *more],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        logs = out / "bags" / "last" / "logs"
        wait_for(lambda: any("recorded 1/" in p.read_text() for p in logs.glob("recorder_*.log")), 120,
                 "the first recorded episode")
    except BaseException:
        proc.kill()
        proc.wait(30)
        raise
    return proc, subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()


@pytest.mark.ros
def test_a_signal_to_last_eval_stops_every_node_it_started(checkpoints, tmp_path):
    """`kill <last-eval>` left its recorder, skill_node, policy_node and env_bridge running with ppid 1. And
    while it runs, a second last-eval given its --namespace is refused, naming its nodes: two runs in one
    namespace sent their checkpoint swaps to each other's same-named nodes (7 of 12 episodes lost in one,
    blamed on a node that stopped answering; issue 38, point 4)."""
    proc, nodes = _eval_under_way(checkpoints["last"], tmp_path / "eval", "--namespace", "/shared")
    try:
        assert len(nodes) >= 4, nodes  # recorder, skill_node, policy_node, env_bridge (the manager may be done)
        second = cli("last-eval", checkpoints["bc"], "--levels", EVAL_LEVEL, "--episodes", "2", "--namespace",
                     "shared", "--no-progress", "--out", tmp_path / "second")
        assert second.returncode == 1, second.stdout + second.stderr[-2000:]
        assert "namespace /shared is in use: /shared/w0/" in second.stderr and "give another --namespace" in \
            second.stderr, second.stderr[-2000:]
        assert not list((tmp_path / "second").rglob("*.mcap"))  # it started nothing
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
    assert "Traceback" not in stderr and proc.returncode > 0, (proc.returncode, stderr[-2000:])  # a status, said
    left = [pid for pid in nodes if os.path.exists(f"/proc/{pid}")]
    assert left == [], left  # every node it started is gone, none left to ppid 1


@pytest.mark.ros
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_to_eval_plain_stops_its_nodes_and_keeps_the_bag(checkpoints, tmp_path, sig):
    """eval_plain.py on SIGTERM or SIGHUP left its 4 nodes with ppid 1, playing on (issue 38, point 6)."""
    log, bag = tmp_path / "out.log", tmp_path / "bag"
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, str(ROOT / "launch_scripts" / "eval_plain.py"), "--checkpoint",
                                 str(checkpoints["last"]), "--levels", "BabyAI-MiniBossLevel-v0", "--episodes", "200",
                                 "--max-steps", "60", "--no-render", "--bag", str(bag), "--namespace", f"plain{sig}"],
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: "recorded 1/" in log.read_text(), 120, "the first recorded episode")
        nodes = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        assert len(nodes) == 4, nodes
        proc.send_signal(sig)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert proc.returncode == 128 + sig, (proc.returncode, log.read_text()[-2000:])
    assert "Traceback" not in log.read_text()
    wait_for(lambda: not [pid for pid in nodes if os.path.exists(f"/proc/{pid}")], 30, "its nodes to be gone")
    assert 1 <= len(load_trajectories(bag)) < 200  # the bag closed, with what was played


@pytest.mark.ros
def test_a_hung_bridge_ends_the_evaluation_in_bounded_time_naming_it(checkpoints, tmp_path):
    """A SIGSTOPped env_bridge hung last-eval without bound (still running 150 s later, silent)."""
    proc, children = _eval_under_way(checkpoints["last"], tmp_path / "eval")
    try:
        (bridge,) = [pid for pid in children if "env_bridge" in Path(f"/proc/{pid}/cmdline").read_text()]
        os.kill(int(bridge), signal.SIGSTOP)
        stopped = time.monotonic()
        _, stderr = proc.communicate(timeout=90)
        took = time.monotonic() - stopped
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert proc.returncode not in (0, None) and "env_bridge stopped by a signal for 5 s (SIGSTOP?)" in stderr, \
        stderr[-2000:]
    # 5 s to be sure it is stopped; then it is continued after its SIGINT, and closes instead of sitting out the
    # grace before a kill (which took 10 s more)
    assert took < 40, took
    left = [pid for pid in children if os.path.exists(f"/proc/{pid}")]
    assert left == [], left


@pytest.mark.ros
def test_a_forged_observation_fails_the_evaluation_instead_of_passing_as_a_success(checkpoints, tmp_path):
    """Another node publishes, during a real team's episode, an end-of-episode Observation with the run's own
    id: before, it turned a long failure into a 1-step success at rc 0 (issue 38, point 1). The recording
    now disagrees with the bridge's own account, and last-eval says so, with the count, and reports nothing."""
    from last_ros.nodes.qos import qos_profile
    from last_ros_msgs.msg import Observation

    want = cli("last-eval", str(checkpoints["last"]), "--levels", EVAL_LEVEL, "--episodes", "4", "--in-process",
               "--no-progress", "--out", str(tmp_path / "local"))
    assert want.returncode == 0 and all(r["steps"] > 1 for r in _rows(tmp_path / "local").values())
    out, forged = tmp_path / "eval", []
    with spinning("/forge/w0", "forger") as node:
        pub = node.create_publisher(Observation, "observation", qos_profile("observation"))

        # at the first step seen once the forger's publisher reaches its own subscription and the team's three
        # (skill_node, policy_node, the recorder): the episode's end, a success, at the next step, under the run's
        # own id (the bridge does not wait for it). Sent before they matched, it was lost to the recorder under
        # load and the run passed; waiting for a step 0 as well, the 4 episodes once ended before they matched
        def forge(msg):
            if not forged and not (msg.terminated or msg.truncated) and pub.get_subscription_count() >= 4:
                forged.append(Observation(episode_id=msg.episode_id, step=msg.step + 1, run_id=msg.run_id, level=msg.level,
                                          seed=msg.seed, image=msg.image, direction=msg.direction, last_action=2,
                                          mission=msg.mission, reward=1.0, terminated=True))
                pub.publish(forged[-1])
        node.create_subscription(Observation, "observation", forge, qos_profile("observation"))
        proc = subprocess.run(["last-eval", str(checkpoints["last"]), "--levels", EVAL_LEVEL, "--episodes", "4",
                               "--namespace", "/forge", "--action-timeout", "3", "--no-progress", "--out", str(out)],
                              capture_output=True, text=True, timeout=300)
    assert forged, proc.stderr[-2000:]
    assert proc.returncode == 1, proc.stdout + proc.stderr[-2000:]
    assert "recorded episode(s) disagree with their bridge's own account" in proc.stderr, proc.stderr[-2000:]
    assert f"episode {forged[0].episode_id} ({EVAL_LEVEL} seed {forged[0].seed})" in proc.stderr, proc.stderr[-2000:]
    assert not (out / "table.md").exists()  # no figure from a forged recording
    assert list((out / "bags" / "last").glob("w0/*.mcap"))  # and what was recorded is kept, to look at


@pytest.mark.ros
def test_a_checkpoint_swapped_in_mid_run_is_named_and_fails_the_evaluation(checkpoints, tmp_path):
    """Someone else swaps policy_node's checkpoint through its lifecycle while last-eval plays (issue 38,
    point 4): before, the later episodes were reported under the first checkpoint's label at rc 0. Every
    Action and Skill now names the file digest of the checkpoint that chose it, and last-eval refuses a row
    whose episodes another model played, naming them."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    from last_ros.nodes.qos import qos_profile
    from last_ros_msgs.msg import Observation

    ended, out = [], tmp_path / "eval"
    with spinning("/swap/w0", "swapper") as node:
        node.create_subscription(Observation, "observation",
                                 lambda m: ended.append(m.episode_id) if m.terminated or m.truncated else None,
                                 qos_profile("observation"))
        change = node.create_client(ChangeState, "/swap/w0/policy_node/change_state")
        setter = node.create_client(SetParameters, "/swap/w0/policy_node/set_parameters")

        def call(client, request):
            wait_for(lambda: client.wait_for_service(timeout_sec=0.1), 60, client.srv_name)
            future = client.call_async(request)
            wait_for(future.done, 30, f"the answer of {client.srv_name}")
            return future.result()

        proc = subprocess.Popen(["last-eval", str(checkpoints["last"]), "--levels", EVAL_LEVEL, "--episodes", "4",
                                 "--namespace", "/swap", "--action-timeout", "5", "--no-progress", "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            wait_for(lambda: ended, 180, "the first episode's end")  # then BC's pi, under LAST's label
            for label in ("deactivate", "cleanup"):
                assert call(change, ChangeState.Request(transition=Transition(label=label))).success, label
            param = Parameter("checkpoint", value=str(checkpoints["bc"])).to_parameter_msg()
            assert call(setter, SetParameters.Request(parameters=[param])).results[0].successful
            for label in ("configure", "activate"):
                assert call(change, ChangeState.Request(transition=Transition(label=label))).success, label
            stdout, stderr = proc.communicate(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 1, stdout + stderr[-2000:]
    assert "were played by another model than" in stderr and str(checkpoints["last"].resolve()) in stderr, \
        stderr[-2000:]
    assert not (out / "table.md").exists()


@pytest.mark.ros
def test_two_evaluations_in_one_namespace_each_keep_to_their_own_episodes(checkpoints, tmp_path):
    """Both teams in /e0 on one domain, as two launches given one namespace are: each answers,
    plays and records only its own run (before, the recorders took the first run id they saw and the teams
    answered each other: stale actions, episodes truncated at step 0)."""
    runs = {"a": (EVAL_LEVEL, 4), "b": ("BabyAI-MiniBossLevel-v0", 3)}
    logs = {k: tmp_path / f"{k}.log" for k in runs}  # files, not pipes: one team's output never waits on the other's
    procs = {k: subprocess.Popen([sys.executable, str(ROOT / "launch_scripts" / "eval_plain.py"), "--checkpoint",
                                  str(checkpoints["last"]), "--levels", level, "--episodes", str(n), "--max-steps",
                                  "40", "--bag", str(tmp_path / k), "--namespace", "e0"], stdout=logs[k].open("w"),
                                 stderr=subprocess.STDOUT)
             for k, (level, n) in runs.items()}
    try:
        wait_for(lambda: all(p.poll() is not None for p in procs.values()), 300, "both teams to end")
    finally:
        for k, p in procs.items():
            if p.poll() is None:  # stopped, its nodes' closing lines say where each stood
                p.send_signal(signal.SIGINT)
                p.wait(30)
                print(f"--- {k}, still running after 300 s:\n{logs[k].read_text()}")
    outputs = {k: log.read_text() for k, log in logs.items()}
    for k, (level, n) in runs.items():
        assert procs[k].returncode == 0, outputs
        trajs = load_trajectories(tmp_path / k)
        assert sorted((t.provenance.level, t.provenance.seed) for t in trajs) == \
            [(level, s) for s in eval_seeds(level, n)]
        assert "truncated at step" not in outputs[k] and "0 truncated for want of an action" in outputs[k]
    # they did share the graph: a team's nodes saw the other's observations, and left them alone
    assert any("foreign observation" in out for out in outputs.values()), outputs
    # and each recorder kept the frames (render is on by default) of its own run only, by their stamps
    # and the missions of its own run only, by their run id (latched: a recorder got the other team's too)
    for k, (level, n) in runs.items():
        stamps = _stamps(tmp_path / k)
        assert stamps["image"] and stamps["image"] <= stamps["observation"], k
        assert sorted(stamps["mission"]) == [(level, s) for s in eval_seeds(level, n)], k


def _stamps(bag):
    """{"observation" | "image": the set of (sec, nanosec) stamps} of a bag's messages on those topics, and
    "mission": the (level, seed) of each mission."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out, missions = {"observation": set(), "image": set()}, []
    for path in bag.glob("*.mcap"):
        with open(path, "rb") as f:
            for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=[t for t in _topics(path) if t.rsplit("/", 1)[-1] in (*out, "mission")]):
                if channel.topic.endswith("/mission"):
                    missions.append((msg.level, msg.seed))
                    continue
                stamp = msg.header.stamp if channel.topic.endswith("/image") else msg.stamp
                out[channel.topic.rsplit("/", 1)[-1]].add((stamp.sec, stamp.nanosec))
    return {**out, "mission": missions}


def _topics(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [c.topic for c in make_reader(f).get_summary().channels.values()]
