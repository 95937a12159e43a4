"""Closed-loop throughput and latency: a checkpoint acting through the three nodes vs. in-process.

Method. The same checkpoint plays the same episodes (one level, the same
evaluation seeds, a step limit, greedy) four ways, each a figure:

  in-process   last_ros.agent.Agent with one episode at a time (B = 1), the
               environment stepped in the same loop: the baseline. Only the
               loop is timed (the checkpoint and the sentence encoder are
               loaded beforehand).
  graph        env_bridge (driver:=policy), skill_node and policy_node as
               their own processes in a namespace of their own, with a
               recorder. Steady state is the bridge's own `finished:` line
               (from its first reset, once the team is matched, to its last
               step); the bag must hold exactly the in-process actions. Per
               step latency is, from the bag, each action's stamp (set by
               policy_node as it publishes) minus its observation's stamp (set
               by env_bridge as it publishes): observation out, p's step,
               skill hop, pi's step, action out. p50 and p99 over all steps.
  step cost    one episode slot of the Agent stepped 1,100 times on recorded
               views: median time of a step around step 10 against around
               step 1,000 (the KV cache makes it flat up to the window, and the
               window flat after). The old way, recomputing the prefix at every
               step (the batch forward pass over t steps), is timed beside it.
  batched      last_ros.evaluate.run_in_process with B environments at once,
               in episode-steps per second, for several B.

The in-process and graph runs alternate (A B, B A, A B) and the ratio is
taken within each repeat; the median ratio is reported.

    ROS_DOMAIN_ID=78 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \\
        ./last run python bench/closed_loop.py --checkpoint runs/demo/last/checkpoint.pt [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

FINISHED = re.compile(r"finished: (\d+) episodes, (\d+) steps in ([\d.]+) s \((\d+) steps/s\)")


class BenchError(RuntimeError):
    """No valid figure: a node failed, or the graph played other episodes than in-process."""


def in_process(ckpt, level, seeds, max_steps):
    from last_ros.envs import Episode

    agent = ckpt.agent(1)
    env = Episode(level, max_steps)
    episodes, steps = [], 0
    t0 = time.perf_counter()
    for seed in seeds:
        view = env.reset(seed)
        agent.reset(0, view.mission, seed)
        actions = []
        while not view.done:
            a, _ = agent.step(view.image[None], [view.direction])
            actions.append(int(a[0]))
            view = env.step(actions[-1])
        episodes.append(actions)
        steps += len(actions)
    dt = time.perf_counter() - t0
    return {"steps": steps, "seconds": dt, "steps_per_s": steps / dt, "actions": episodes}


def graph(checkpoint, skills, level, seeds, max_steps, namespace):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from last_ros.nodes.processes import RECORDED
    from last_ros.data import load_trajectories
    from last_ros.evaluate.graph import finish_team, start_team

    with tempfile.TemporaryDirectory() as tmp:
        bag, got = Path(tmp) / "bag", [0]

        def on_line(node, line):
            m = RECORDED.search(line) if node == "recorder" else None
            if m:
                got[0] = int(m.group(1))

        t0 = time.perf_counter()
        team = start_team(namespace, checkpoint, skills, [level], [seeds[0]], len(seeds), bag, max_steps=max_steps,
                          on_line=on_line)
        try:
            if finish_team(team, lambda: got[0]):
                raise BenchError("a node failed:\n" + "\n".join(x for p in team.values() for x in p.lines[-3:]))
        finally:
            for p in team.values():
                p.stop()
        wall = time.perf_counter() - t0
        m = next((FINISHED.search(x) for x in team["env_bridge"].lines if FINISHED.search(x)), None)
        trajs = sorted(load_trajectories(bag), key=lambda t: t.provenance.seed)
        sent, acted = {}, {}
        (path,) = bag.glob("*.mcap")
        with open(path, "rb") as f:
            for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                stamp = msg.stamp.sec + msg.stamp.nanosec * 1e-9 if hasattr(msg, "stamp") else None
                key = (getattr(msg, "episode_id", None), getattr(msg, "step", None))
                if channel.topic.endswith("/observation") and not (msg.terminated or msg.truncated):
                    sent.setdefault(key, stamp)
                elif channel.topic.endswith("/action"):
                    acted.setdefault(key, stamp)
    latency = sorted(1000 * (acted[k] - sent[k]) for k in acted if k in sent)
    steps, seconds = int(m.group(2)), float(m.group(3))
    return {"steps": steps, "seconds": seconds, "steps_per_s": steps / seconds, "wall_s": wall,
            "latency_ms": latency, "actions": [t.actions.tolist() for t in trajs]}


def step_cost(ckpt, views, n=1100, around=(10, 1000), width=5):
    """Median seconds of one Agent step near each step of `around`; and the prefix recomputation's."""
    from last_ros.models.transformers import previous_skill

    agent = ckpt.agent(1)
    agent.reset(0, "go to the red ball", 0)
    times = []
    for t in range(n):
        v = views[t % len(views)]
        t0 = time.perf_counter()
        agent.step(v[0][None], [v[1]])
        times.append(time.perf_counter() - t0)
    cached = {a: statistics.median(times[a - width:a + width]) for a in around}
    # The old Stepper: the batch forward pass over the t steps so far, at every step.
    models, K = ckpt.models, ckpt.config.K
    G = ckpt.goals("go to the red ball")[None]
    prefix = {}
    for t in (10, 50, 500, 1000):
        imgs = torch.as_tensor(np.stack([views[i % len(views)][0] for i in range(t)]))[None].long()
        dirs = torch.tensor([views[i % len(views)][1] for i in range(t)])[None]
        batch = {"images": imgs, "directions": dirs, "actions": torch.zeros(1, t, dtype=torch.long), "G": G,
                 "mask": torch.ones(1, t, dtype=torch.bool)}
        k = torch.nn.functional.one_hot(torch.zeros(1, t, dtype=torch.long), K).float()
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            with torch.no_grad():
                if "p" in models:
                    models["p"](batch, previous_skill(k))
                starts = torch.zeros(1, t, dtype=torch.bool)
                starts[:, 0] = True  # one skill for the whole prefix (a skill-scoped pi needs its start)
                models["pi"](batch, k if models["pi"].use_skills else None, starts)
            runs.append(time.perf_counter() - t0)
        prefix[t] = statistics.median(runs)
    return {"cached_s": cached, "prefix_s": prefix}


def batched(ckpt, level, seeds, max_steps, sizes):
    from last_ros.evaluate import run_in_process

    out = {}
    for b in sizes:
        t0 = time.perf_counter()
        res = run_in_process(ckpt, level, seeds, max_steps=max_steps, batch=b)
        dt = time.perf_counter() - t0
        out[b] = sum(r.steps for r in res) / dt
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=Path("runs/demo/last/checkpoint.pt"))
    ap.add_argument("--level", default="BabyAI-BossLevel-v0")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch-sizes", default="1,8,32,64")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    from last_ros.agent import Checkpoint
    from last_ros.envs import Episode
    from last_ros.envs.levels import eval_seeds

    torch.set_num_threads(1)  # as the nodes run (nodes/model.py)
    ckpt = Checkpoint(args.checkpoint)
    ckpt.goals.warm()
    seeds = list(eval_seeds(args.level, args.episodes))
    for s in seeds:  # every mission embedded before anything is timed
        ckpt.goals(Episode(args.level).reset(s).mission)
    print(f"checkpoint {args.checkpoint} ({ckpt.name}, window {ckpt.config.window}, "
          f"{sum(p.numel() for p in ckpt.models.parameters()) / 1e6:.2f} M parameters), {args.level}, "
          f"{args.episodes} episodes of at most {args.max_steps} steps, {platform.node()}, torch threads 1")

    rows = []
    for r in range(args.repeats):
        order = ("in-process", "graph") if r % 2 == 0 else ("graph", "in-process")
        got = {}
        for what in order:
            got[what] = (in_process(ckpt, args.level, seeds, args.max_steps) if what == "in-process" else
                         graph(args.checkpoint, ckpt.method.skills, args.level, seeds, args.max_steps, f"/bench{r}"))
        if got["graph"]["actions"] != got["in-process"]["actions"]:
            raise BenchError("the graph played other episodes than in-process")
        ratio = got["graph"]["steps_per_s"] / got["in-process"]["steps_per_s"]
        lat = got["graph"]["latency_ms"]
        rows.append({"in_process": got["in-process"]["steps_per_s"], "graph": got["graph"]["steps_per_s"],
                     "ratio": ratio, "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                     "steps": got["graph"]["steps"], "graph_wall_s": got["graph"]["wall_s"]})
        print(f"repeat {r + 1} ({' then '.join(order)}): in-process {rows[-1]['in_process']:.0f} steps/s, graph "
              f"{rows[-1]['graph']:.0f} steps/s, ratio {ratio:.2f}; latency p50 {rows[-1]['p50_ms']:.2f} ms, "
              f"p99 {rows[-1]['p99_ms']:.2f} ms over {len(lat)} steps; same actions: yes")

    env = Episode(args.level)
    views = [(v.image, v.direction) for v in [env.reset(seeds[0])] + [env.step(2) for _ in range(60)]]
    cost = step_cost(ckpt, views)
    sizes = [int(b) for b in args.batch_sizes.split(",")]
    thr = batched(ckpt, args.level, list(eval_seeds(args.level, max(sizes))), args.max_steps, sizes)

    med = lambda k: statistics.median(r[k] for r in rows)  # noqa: E731
    c = cost["cached_s"]
    summary = {
        "in_process_steps_per_s": med("in_process"), "graph_steps_per_s": med("graph"), "ratio": med("ratio"),
        "ratio_range": [min(r["ratio"] for r in rows), max(r["ratio"] for r in rows)],
        "latency_p50_ms": med("p50_ms"), "latency_p99_ms": med("p99_ms"),
        "step_ms": {str(k): 1000 * v for k, v in c.items()}, "step_1000_over_10": c[1000] / c[10],
        "prefix_recompute_ms": {str(k): 1000 * v for k, v in cost["prefix_s"].items()},
        "batched_episode_steps_per_s": {str(k): v for k, v in thr.items()}, "repeats": rows,
    }
    print("\nsummary")
    print(f"  closed loop     in-process {summary['in_process_steps_per_s']:.0f} steps/s, through the nodes "
          f"{summary['graph_steps_per_s']:.0f} steps/s: ratio {summary['ratio']:.2f} "
          f"(repeats {summary['ratio_range'][0]:.2f} to {summary['ratio_range'][1]:.2f}; target >= 0.5)")
    print(f"  latency         per step through the graph p50 {summary['latency_p50_ms']:.2f} ms, "
          f"p99 {summary['latency_p99_ms']:.2f} ms (target p99 < 10 ms)")
    print(f"  step cost       p + pi with the KV cache: {1000 * c[10]:.2f} ms at step 10, {1000 * c[1000]:.2f} ms at "
          f"step 1000, ratio {summary['step_1000_over_10']:.2f} (target <= 1.5); recomputing the prefix: "
          + ", ".join(f"{1000 * v:.1f} ms at {k}" for k, v in cost["prefix_s"].items()))
    print("  batched         in-process evaluation: " + ", ".join(f"B={b} {v:.0f}" for b, v in thr.items())
          + " episode-steps/s")
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
