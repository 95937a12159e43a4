"""Step 3 on the live ROS graph: zero-shot episodes through env_bridge, skill_node and policy_node.

For each worker an env_bridge (driver:=policy), a skill_node (for a method
with skills), a policy_node and a recorder run as their own processes in
namespace /e<run>/w<i> (a run of its own), as `ros2 run` would start them; worker i takes seeds
first+i, first+i+W, ... of every level, so the episodes are exactly those of
the in-process evaluation with the same seeds. The recorder's bags are the
result: the reader decodes each episode with the skills it was run under.
Checkpoints evaluated one after another keep their model nodes: each takes the
next checkpoint through its lifecycle (as nav2 swaps a map), and a new bridge
and recorder play and record its run.
"""

from __future__ import annotations

import os
import sys
import time
import uuid
from collections import Counter
from pathlib import Path

from ..data import load_trajectories
from ..data.account import audit, listed
from ..models.checkpoint import file_digest
from ..nodes.processes import BRIDGE_STALL_S, RECORDED, STARVED, NodeProcess, finish_pair, stop_after_interrupt
from .rollout import EpisodeResult


BRIDGE_AFTER_BAG_S = 30  # the bridge's last delivery takes at most 10 s
MODEL_NODES = ("skill_node", "policy_node")
TEAM_NODES = ("env_bridge", "recorder", *MODEL_NODES)


class GraphRunError(RuntimeError):
    """A node failed (at start-up or on the way); the message names it and quotes its last lines."""


def start_team(namespace: str, checkpoint: Path, skills: bool, levels: list[str], first_seeds: list[int],
               episodes: int, bag: Path | None = None, *, seed_stride: int = 1, max_steps: int = 0, greedy: bool = True,
               device: str = "cpu", action_timeout_s: float = 30.0, logs: Path | None = None, on_line=None,
               env: dict | None = None, run_id: str = "", reload: bool = False, watchers: int = 0,
               render: bool = False, running: dict | None = None, window: int = 0,
               account: Path | None = None, credit_file: Path | None = None) -> dict:
    """Start one closed loop in `namespace`: recorder (if `bag`), skill_node (if `skills`), policy_node,
    and env_bridge (driver:=policy), each its own process. The model nodes configure and activate
    themselves (autostart): a lifecycle manager cannot tell two same-named nodes apart, and a team may
    share its namespace with another (eval_plain's default /e0). `on_line(node, line)` sees their output. With `episodes` 0 the
    bridge plays until stopped; with `reload` the skill node follows the checkpoint file. `watchers`: more
    nodes subscribed to the team's topics (a viewer, a monitor) that the bridge and the model nodes wait
    for, so they see every episode whole;
    `render`: the bridge publishes each step's frame on `image` (and the recorder keeps it). `running`: model
    nodes already up in `namespace` with this checkpoint and run id (run_on_graph's), taken instead of new ones.
    `window`: the model nodes' causal attention span (0: each checkpoint's own), as last-eval --window.
    `account`: the file of the bridge's own account of its episodes (data/account.py), for its recording
    to be checked against. `credit_file`: the bridge begins only as many episodes as it says (online RL's
    pacing)."""
    run_id = run_id or uuid.uuid4().hex[:12]  # the bridge's, and the only one the team answers or records
    # each model node's answers go to the next node (policy_node; the bridge) and to the recorder
    model = {"checkpoint": str(Path(checkpoint).resolve()), "device": device, "greedy": greedy, "run_id": run_id,
             "wait_for_subscribers": 1 + (bag is not None) + watchers, "window": int(window)}
    log = (lambda name: logs / f"{name}_{namespace.strip('/').split('/')[-1]}.log") if logs else (lambda name: None)  # noqa: E731
    line = (lambda name: (lambda text: on_line(name, text))) if on_line else (lambda name: None)  # noqa: E731
    team = {}
    if bag is not None:
        team["recorder"] = NodeProcess("recorder", namespace, {"bag": str(bag), "episodes": episodes * len(levels),
                                                               "run_id": run_id}, log("recorder"), line("recorder"), env)
    running = running or {}
    if skills:
        team["skill_node"] = running.get("skill_node") or NodeProcess(
            "skill_node", namespace, {**model, "reload": reload}, log("skill_node"), line("skill_node"), env)
    team["policy_node"] = running.get("policy_node") or NodeProcess("policy_node", namespace, model,
                                                                    log("policy_node"), line("policy_node"), env)
    subscribers = len(team) + watchers
    # The bridge starts its first episode once the recorder, skill_node and policy_node are matched.
    team["env_bridge"] = NodeProcess("env_bridge", namespace, {
        "driver": "policy", "levels": list(levels), "episodes": episodes, "seed": list(first_seeds),
        "seed_stride": seed_stride, "max_steps": max_steps, "action_timeout_s": action_timeout_s,
        "wait_for_subscribers": subscribers, "run_id": run_id, "render": render,
        "account": str(account or ""), "credit_file": str(credit_file or "")}, log("env_bridge"),
        line("env_bridge"), env)
    return team


def failed_member(team: dict, skip=("env_bridge",)):
    """The first member of a team that has exited when it should not have (a model node at all, the
    recorder with a non-zero status: its run may end), or None."""
    for name, proc in team.items():
        code = proc.poll()
        if name not in skip and code is not None and (name != "recorder" or code):
            return proc
    return None


def finish_team(team: dict, recorded=None, say=None, keep: bool = False) -> int:
    """Wait for the team's bridge to play its episodes (a model node or recorder that dies first is a
    GraphRunError), let the recorder take them all (`recorded()`: its count so far), stop the model
    nodes (unless `keep`: they go on to another run). 0 if every node succeeded. A bridge still running
    `BRIDGE_AFTER_BAG_S` after its recorder closed a bag of every episode is stopped (its interrupt line says
    what it was doing) and the run fails, as does a bridge that looks hung (NodeProcess.stalled)."""
    bridge, rec = team["env_bridge"], team.get("recorder")
    while bridge.poll() is None:
        proc = failed_member(team)
        late = rec is not None and rec.poll() is not None and time.monotonic() - rec.exited > BRIDGE_AFTER_BAG_S
        hung = bridge.stalled(BRIDGE_STALL_S)
        if proc is not None or late or hung:
            for p in team.values():
                p.stop()  # first: their closing lines say where each stood
            if hung:
                raise GraphRunError(f"{bridge.name} {hung}; the team was stopped:\n" + "\n".join(bridge.lines[-4:]))
            if late:
                raise GraphRunError(f"{bridge.name} did not end within {BRIDGE_AFTER_BAG_S} s of its recorder "
                                    "closing the bag:\n" + "\n".join(bridge.lines[-4:]))
            why = [x for p in team.values() if p is not proc for x in p.lines if "[ERROR]" in x or "[FATAL]" in x]
            raise GraphRunError(f"{proc.name} exited with status {proc.proc.returncode} before the episodes "
                                "ended:\n" + "\n".join(proc.lines[-4:] + why[-4:]))
        time.sleep(0.05)
    if "recorder" in team:
        status = finish_pair(bridge, team["recorder"], recorded, say)
    else:
        status = int(bridge.wait() != 0)
    for name, proc in team.items():  # the model nodes
        if keep and name in MODEL_NODES:
            continue  # they go on to the next run
        if proc.stop() != 0 and name in MODEL_NODES:
            status = 1
    return status


def run_on_graph(runs: list[tuple[Path, str, bool, Path]], level_seeds: dict[str, int], episodes: int, *,
                 workers: int = 1, max_steps: int = 0, greedy: bool = True, device: str = "cpu",
                 action_timeout_s: float = 30.0, say=None, on_episode=None, namespace: str = "",
                 render: bool = False, window: int = 0) -> list[list[EpisodeResult]]:
    """Run `episodes` per level (first seeds `level_seeds`) of each run (checkpoint, label, whether its
    method has skills, its folder) in turn, through `workers` teams of nodes; each run's bags go to
    <folder>/w<i>, and its episodes, read back from them, are its list of the result.

    A worker's skill_node and policy_node start once, with the first run that needs them, and each later
    run swaps their checkpoint and run id through their lifecycle: a run without skills leaves the skill
    node unconfigured (its model freed) until one with skills. Their logs go to the first run's folder.
    `on_episode(worker)` is called as each episode is recorded (progress). `namespace`: the teams run in
    <namespace>/w<i>, so a viewer's topics hold across runs (default: /e<a new id>; run ids keep
    evaluations apart either way); `render`: the bridges publish their frames for it."""
    say = say or (lambda text: print(text, file=sys.stderr))
    levels = list(level_seeds)
    workers = max(1, min(workers, episodes))
    root = "/" + namespace.strip("/") if namespace.strip("/") else f"/e{uuid.uuid4().hex[:8]}"
    models = [{} for _ in range(workers)]  # worker -> {name: its NodeProcess}, kept across runs
    started, previous = set(), []  # the model nodes every worker has, and those the last run configured
    client, everyone, results = None, [], []
    try:
        if namespace.strip("/"):  # a namespace of the caller's choosing: another run's nodes may hold it
            from ..nodes.lifecycle_manager import LifecycleClient

            client = LifecycleClient(root)
            ours = {f"{root}/w{w}/{n}" for w in range(workers) for n in TEAM_NODES}
            if there := client.nodes_in(root, ours):
                raise GraphRunError(f"namespace {root} is in use: {', '.join(there[:4])}{', ...' if len(there) > 4 else ''}"
                                    " already run there; two runs whose nodes share names answer each other's "
                                    "lifecycle calls and lose episodes: give another --namespace, or none (a new one)")
        for checkpoint, label, skills, out in runs:
            logs = out / "logs"
            logs.mkdir(parents=True, exist_ok=True)
            env = {"ROS_LOG_DIR": str((logs / "ros").resolve())} if "ROS_LOG_DIR" not in os.environ else {}
            done, starved = Counter(), set()

            def on_line(w, done=done, starved=starved):
                def on(node, line):
                    m = RECORDED.search(line) if node == "recorder" else None
                    if m:
                        for _ in range(int(m.group(1)) - done[w]):
                            if on_episode is not None:
                                on_episode(w)
                        done[w] = int(m.group(1))
                    elif node == "env_bridge" and ("truncated at step" in line or "[ERROR]" in line
                                                   or "[FATAL]" in line):
                        say(line)
                        m = STARVED.search(line)
                        if m:
                            starved.add((m.group(1), int(m.group(2))))
                return on

            run_id = uuid.uuid4().hex[:12]
            need = ["skill_node", "policy_node"] if skills else ["policy_node"]
            every = lambda names: [f"{root}/w{w}/{n}" for w in range(workers) for n in names]  # noqa: E731
            swap = every([n for n in need if n in previous])  # active with the last run
            wake = every([n for n in need if n in started and n not in previous])  # left unconfigured
            idle = every([n for n in previous if n not in need])
            if (swap or wake or idle) and client is None:
                from ..nodes.lifecycle_manager import LifecycleClient

                client = LifecycleClient(root)

            def lifecycle(step):
                try:
                    step()
                except RuntimeError as exc:
                    raise GraphRunError(f"{label}: {exc}; logs in {logs}") from None

            # Deactivated, the model nodes answer nothing and take no observations, so the new bridge waits for
            # them: it and its recorder start while the nodes load the next checkpoint
            if swap + idle:
                lifecycle(lambda: client.transition(swap + idle, "deactivate"))
            teams = []
            for w in range(workers):
                team = start_team(f"{root}/w{w}", checkpoint, skills, levels, [level_seeds[lv] + w for lv in levels],
                                  episodes // workers + (w < episodes % workers), out / f"w{w}", seed_stride=workers,
                                  max_steps=max_steps, greedy=greedy, device=device, action_timeout_s=action_timeout_s,
                                  logs=logs, on_line=on_line(w), env=env, run_id=run_id, render=render,
                                  running=models[w], window=window, account=out / f"w{w}.account.jsonl")
                fresh = {n: team[n] for n in need if n not in models[w]}
                models[w].update(fresh)
                everyone += [p for n, p in team.items() if n not in MODEL_NODES] + list(fresh.values())
                teams.append(team)
            started, previous = started | set(need), need
            if swap + idle:
                lifecycle(lambda: client.transition(swap + idle, "cleanup"))
            if swap + wake:
                lifecycle(lambda: client.start(swap + wake, {"checkpoint": str(Path(checkpoint).resolve()),
                                                             "run_id": run_id}))
            try:
                for w, team in enumerate(teams):
                    if finish_team(team, lambda: done[w], lambda text: say(f"{text}; logs in {logs}"), keep=True):
                        raise GraphRunError(f"worker {w} failed; logs in {logs}")
            except GraphRunError as exc:
                raise GraphRunError(f"{exc}\n(logs in {logs})") from None
            trajs = [load_trajectories(out / f"w{w}") for w in range(workers)]
            if problems := audit([(f"w{w}", trajs[w], out / f"w{w}.account.jsonl") for w in range(workers)]):
                raise GraphRunError(f"{label}: {problems}\nNo result is reported from them (bags in {out}).")
            if others := played_by_others([t for ts in trajs for t in ts], checkpoint):
                raise GraphRunError(f"{label}: {others}\nNo result is reported under its label (bags in {out}).")
            mine = [result_of(t, label) for t in sorted((t for ts in trajs for t in ts),
                                                        key=lambda t: (t.provenance.level, t.provenance.seed))]
            for r in mine:
                r.starved = (r.level, r.seed) in starved
            results.append(mine)
        for w, m in enumerate(models):  # the model nodes, once every run is played
            failed = [p.name for p in m.values() if p.stop() != 0]
            if failed:
                raise GraphRunError(f"worker {w}: {', '.join(failed)} did not exit cleanly")
    except KeyboardInterrupt:
        say("interrupted: closing the bags (recorded episodes are kept)")
        stop_after_interrupt(everyone)
        raise
    finally:
        for p in everyone:
            p.stop()
        if client is not None:
            client.close()
    return results


def played_by_others(trajs, checkpoint: Path) -> str:
    """"" if every episode was answered by `checkpoint` alone (its file digest on each Action and Skill),
    else the count and the first few episodes named with the models that played them (a checkpoint swapped
    in mid-run by someone else, the nodes of another run answering)."""
    want = file_digest(Path(checkpoint).read_bytes())
    wrong = [t for t in trajs if len(t) and t.models != (want,)]  # an episode of no step had no one answer it
    if not wrong:
        return ""
    named = [f"episode {t.provenance.episode_id} ({t.provenance.level} seed {t.provenance.seed}): "
             f"{', '.join(t.models) or 'no model named'}" for t in wrong]
    return f"{len(wrong)} of {len(trajs)} episodes were played by another model than {checkpoint} ({want}):" + listed(named)


def result_of(traj, label: str) -> EpisodeResult:
    """An evaluation episode read back from its bag."""
    skills = traj.skills.tolist() if traj.skills is not None else []
    betas = traj.betas.astype(int).tolist() if traj.betas is not None else []
    return EpisodeResult(label, traj.provenance.level, int(traj.provenance.seed), traj.success, len(traj),
                         float(traj.rewards[-1]) if len(traj.rewards) else 0.0, bool(traj.truncated), traj.goal,
                         traj.actions.tolist(), skills, betas, bag=traj.provenance.bag,
                         episode_id=int(traj.provenance.episode_id))
