"""Recording throughput: BabyAI bot steps per second through the ROS graph vs. in-process.

Method. The same bot (minigrid's BabyAIBot through `Expert`) drives the same
levels on the same seeds two ways:

  in-process  one `Episode(level)` per level, reused across seeds as the bridge
              does, and one `Expert` on it; reset(seed) -> start() -> act/step
              until done. Only that loop is timed: imports and env
              construction are not.
  ROS graph   a recorder and an env_bridge (driver:=expert), each its own
              process, in a namespace of their own, until the recorder has
              written every episode and both have exited. Two figures:
              steady state, the bridge's own `finished:` line (its loop from
              the moment the recorder is matched to the last step, start-up
              excluded), and end to end, from launching the processes to the
              recorder's exit (start-up, discovery and bag closing included).

A seed on which the bot fails or overruns its planning budget is skipped and the
next one taken, in both paths alike, so both run the same episodes; steps are
every env step taken, a skipped seed's partial episode included. The bag is
read back with `load_trajectories` and must hold the in-process episodes
exactly (level, seed and every action); any difference stops the benchmark.

Each repeat runs both paths back to back, alternating which goes first
(A B, B A, ...), because this machine is noisy and drifts; the ratio
ROS / in-process is taken within each repeat and the median of those paired
ratios is reported.

    ROS_DOMAIN_ID=77 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \\
        ./last run python bench/record_throughput.py [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import yaml

from last_ros.envs import PLANNING_BUDGET, Episode, Expert, ExpertError, check_level
from last_ros.envs.levels import TRAIN_SEED_START

DEFAULT_LEVELS = ("BabyAI-GoToLocal-v0", "BabyAI-PutNextLocal-v0", "BabyAI-BossLevel-v0")
MAX_SKIPS = 20  # the bridge's default max_skips: consecutive skipped seeds before a level is abandoned
FINISHED = re.compile(r"finished: (\d+) episodes, (\d+) steps in ([\d.]+) s \((\d+) steps/s\), (\d+) successes, "
                      r"(\d+) seeds skipped, (\d+) stale or duplicate actions ignored")


class BenchError(RuntimeError):
    """The benchmark cannot give a valid figure: a node failed, timed out, or recorded something else."""


# --------------------------------------------------------------------------- in-process


def in_process(levels, episodes: int, seed_start: int, budget: int) -> dict:
    """The bot on one env per level, as the bridge runs it, minus ROS."""
    seconds, steps, skipped, recorded = 0.0, 0, [], []
    for level in levels:
        env = Episode(level)  # constructed outside the timed loop
        expert = Expert(env, budget)
        done, seed, skips = 0, seed_start, 0
        t0 = time.perf_counter()
        while done < episodes and skips < MAX_SKIPS:
            step = env.reset(seed)
            actions = []
            try:
                expert.start()
                while not step.done:
                    action, _ = expert.act()
                    step = env.step(action)
                    actions.append(action)
            except ExpertError as exc:
                skipped.append(f"{level} seed {seed} ({type(exc).__name__})")
                skips += 1
            else:
                recorded.append((level, seed, actions))
                done, skips = done + 1, 0
            steps += len(actions)
            seed += 1
        seconds += time.perf_counter() - t0
        env.close()
    return {"steps": steps, "seconds": seconds, "rate": steps / seconds, "skipped": skipped,
            "episodes": recorded}


# --------------------------------------------------------------------------- ROS graph


def through_ros(levels, episodes: int, seed_start: int, budget: int, work: Path, tag: str,
                timeout_s: float) -> dict:
    """A recorder and an env_bridge as processes; returns the figures and the bag read back."""
    from last_ros.nodes.processes import NodeProcess
    from last_ros.data import ReadStats, load_trajectories

    # A namespace per run (and per benchmark process) so no other bridge or recorder can cross-talk.
    namespace = f"/bench{os.getpid()}_{tag}"
    bag = work / tag
    env = {"ROS_LOG_DIR": str(work / "ros_log")}
    t0 = time.perf_counter()
    recorder = NodeProcess("recorder", namespace, {"bag": str(bag), "episodes": len(levels) * episodes},
                           work / f"{tag}_recorder.log", env=env)
    bridge = NodeProcess("env_bridge", namespace, {
        "driver": "expert", "levels": list(levels), "episodes": episodes, "seed": seed_start, "seed_stride": 1,
        "expert_budget": budget, "wait_for_subscribers": 1,
    }, work / f"{tag}_env_bridge.log", env=env)
    procs = {"recorder": recorder, "env_bridge": bridge}
    exited: dict[str, float] = {}
    try:
        # Short polling of both, so each exit is timed when it happens, whichever comes first.
        while len(exited) < 2:
            now = time.perf_counter()
            for name, proc in procs.items():
                if name not in exited and proc.poll() is not None:
                    exited[name] = now
            for name in exited:
                if procs[name].poll() != 0:
                    raise BenchError(f"{name} exited with status {procs[name].poll()}")
            if "env_bridge" in exited and "recorder" not in exited and now - exited["env_bridge"] > 30:
                raise BenchError("the recorder did not finish within 30 s of the bridge's end")
            if now - t0 > timeout_s:
                raise BenchError(f"not finished after {timeout_s:.0f} s")
            time.sleep(0.01)
    except BaseException as exc:
        for proc in (bridge, recorder):
            proc.stop()
        if isinstance(exc, BenchError):
            raise BenchError(f"ROS run {tag}: {exc}; logs: {work}/{tag}_*.log\n" + tail(bridge, recorder)) from None
        raise
    for proc in procs.values():
        proc.wait()  # joins the output reader and closes the log
    end_to_end = exited["recorder"] - t0

    line = next((m for m in map(FINISHED.search, reversed(bridge.lines)) if m), None)
    if line is None:
        raise BenchError(f"ROS run {tag}: no `finished:` line from the bridge\n" + tail(bridge, recorder))
    n_episodes, steps, rate, _, n_skipped, ignored = map(int, line.group(1, 2, 4, 5, 6, 7))
    # The line rounds seconds to 0.1 s but prints steps/s from the exact time:
    # steps / rate recovers the loop time to within 0.1 %, not a few per cent.
    seconds = steps / rate if rate else float(line.group(3))

    # The reader rebuilds episodes from observations and actions only; the
    # mission topic is counted so that a bag missing some shows up anyway.
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"].rsplit("/", 1)[-1]: t["message_count"]
              for t in meta["topics_with_message_count"]}

    stats = ReadStats()
    t = time.perf_counter()
    trajectories = load_trajectories(bag, stats)
    decode_s = time.perf_counter() - t
    return {
        "steps": steps, "seconds": seconds, "rate": steps / seconds,
        "end_to_end_s": end_to_end, "end_to_end_rate": steps / end_to_end,
        "bridge_episodes": n_episodes, "bridge_skipped": n_skipped, "ignored_actions": ignored,
        "bag_bytes": sum(f.stat().st_size for f in bag.rglob("*.mcap")), "decode_s": decode_s,
        "missions": counts.get("mission", 0), "incomplete": stats.incomplete, "trajectories": trajectories,
    }


def tail(*procs, n=8) -> str:
    return "\n".join(f"  {p.name}: {line}" for p in procs for line in p.lines[-n:])


def verify(base: dict, ros: dict, tag: str) -> None:
    """The bag must hold exactly the in-process episodes, and the bridge must have stepped as often."""
    want = base["episodes"]
    got = [(tr.provenance.level, tr.provenance.seed, tr.actions.tolist()) for tr in ros["trajectories"]]
    problems = []
    if ros["steps"] != base["steps"]:
        problems.append(f"the bridge took {ros['steps']} steps, in-process {base['steps']}")
    if ros["bridge_skipped"] != len(base["skipped"]):
        problems.append(f"the bridge skipped {ros['bridge_skipped']} seed(s), in-process {len(base['skipped'])} "
                        f"({'; '.join(base['skipped']) or 'none'})")
    if ros["ignored_actions"]:
        problems.append(f"the bridge ignored {ros['ignored_actions']} action(s)")
    bag_steps, base_steps = sum(len(a) for *_, a in got), sum(len(a) for *_, a in want)
    if bag_steps != base_steps:
        problems.append(f"the bag holds {bag_steps} steps in {len(got)} episodes, "
                        f"in-process {base_steps} in {len(want)}")
    mismatched = [(w, g) for w, g in zip(want, got) if w != g]
    if mismatched:
        (lw, sw, aw), (lg, sg, ag) = mismatched[0]
        if (lw, sw) != (lg, sg):
            first = f"in-process {lw} seed {sw}, bag {lg} seed {sg}"
        else:
            t = next((i for i, (x, y) in enumerate(zip(aw, ag)) if x != y), min(len(aw), len(ag)))
            first = f"{lw} seed {sw}: actions differ from step {t} ({len(aw)} in-process, {len(ag)} in the bag)"
        problems.append(f"{len(mismatched)} episode(s) differ, the first: {first}")
    elif len(got) != len(want):
        problems.append(f"the bag holds {len(got)} complete episodes, in-process {len(want)}")
    if problems:
        raise BenchError(f"ROS run {tag}: the ROS graph did not record what the bot did in-process:\n  "
                         + "\n  ".join(problems))


# --------------------------------------------------------------------------- report


def median(rows, key):
    return statistics.median(r[key] for r in rows)


def spread(rows, key) -> str:
    return f"(repeats {min(r[key] for r in rows):.2f} to {max(r[key] for r in rows):.2f})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", default=",".join(DEFAULT_LEVELS), help="comma-separated BabyAI ids")
    ap.add_argument("--episodes", type=int, default=30, help="episodes per level (default 30)")
    ap.add_argument("--repeats", type=int, default=3, help="A/B pairs (default 3)")
    ap.add_argument("--seed-start", type=int, default=TRAIN_SEED_START, help=f"first seed (default {TRAIN_SEED_START})")
    ap.add_argument("--expert-budget", type=int, default=PLANNING_BUDGET,
                    help="grid cells the bot's searches may expand per episode (both paths)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds one ROS run may take (default 300)")
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    ap.add_argument("--keep", action="store_true", help="keep the bags and node logs (kept anyway on failure)")
    args = ap.parse_args(argv)
    levels = [lv.strip() for lv in args.levels.split(",") if lv.strip()]
    try:
        for lv in levels:
            check_level(lv)
        if args.episodes < 1 or args.repeats < 1:
            raise ValueError("--episodes and --repeats must be >= 1")
    except ValueError as exc:
        ap.error(str(exc))

    from rclpy.utilities import get_rmw_implementation_identifier

    work = Path(tempfile.mkdtemp(prefix="last_ros_bench_"))
    print(f"recording throughput: {', '.join(levels)}")
    print(f"  {args.episodes} episodes per level, seeds {args.seed_start}.., {args.repeats} repeat(s), "
          f"expert budget {args.expert_budget:,} cells")
    print(f"  {os.cpu_count()} CPU(s), Python {platform.python_version()}, {get_rmw_implementation_identifier()}, "
          f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}, work folder {work}")
    print()

    rows = []
    try:
        for r in range(args.repeats):
            tag = f"r{r + 1}"
            order = ("in-process", "ros") if r % 2 == 0 else ("ros", "in-process")
            for which in order:
                if which == "in-process":
                    base = in_process(levels, args.episodes, args.seed_start, args.expert_budget)
                else:
                    ros = through_ros(levels, args.episodes, args.seed_start, args.expert_budget, work, tag,
                                      args.timeout)
            verify(base, ros, tag)
            row = {
                "repeat": r + 1, "order": " then ".join(order), "steps": base["steps"],
                "episodes": len(base["episodes"]), "skipped": len(base["skipped"]),
                "in_process_s": base["seconds"], "in_process_rate": base["rate"],
                "ros_s": ros["seconds"], "ros_rate": ros["rate"],
                "ros_end_to_end_s": ros["end_to_end_s"], "ros_end_to_end_rate": ros["end_to_end_rate"],
                "ratio": ros["rate"] / base["rate"], "ratio_end_to_end": ros["end_to_end_rate"] / base["rate"],
                "bag_bytes": ros["bag_bytes"], "decode_s": ros["decode_s"], "bag_missions": ros["missions"],
            }
            rows.append(row)
            print(f"repeat {r + 1} ({row['order']}): {row['episodes']} episodes, {row['steps']} steps, "
                  f"{row['skipped']} seed(s) skipped, bag matches in-process")
            print(f"  in-process           {row['in_process_s']:7.2f} s  {row['in_process_rate']:7.0f} steps/s")
            print(f"  ROS graph, steady    {row['ros_s']:7.2f} s  {row['ros_rate']:7.0f} steps/s  "
                  f"ratio {row['ratio']:.2f}")
            print(f"  ROS graph, start-up  {row['ros_end_to_end_s']:7.2f} s  {row['ros_end_to_end_rate']:7.0f} steps/s  "
                  f"ratio {row['ratio_end_to_end']:.2f}")
            print(f"  bag {row['bag_bytes'] / 1e6:.2f} MB, read back in {row['decode_s']:.2f} s")
            if ros["missions"] < ros["bridge_episodes"]:
                print(f"  note: the bag holds {ros['missions']} mission messages for {ros['bridge_episodes']} "
                      "episodes (the episodes are complete: observations carry the mission too)")
            sys.stdout.flush()
    except BenchError as exc:
        print(f"\nFAILED: {exc}\n(bags and logs kept in {work})", file=sys.stderr)
        return 1

    med = {k: median(rows, k) for k in ("in_process_rate", "ros_rate", "ros_end_to_end_rate", "ratio",
                                        "ratio_end_to_end", "bag_bytes", "decode_s", "in_process_s", "ros_s",
                                        "ros_end_to_end_s")}
    n = len(rows)
    steps = rows[0]["steps"]
    print()
    print(f"medians of {n} repeat(s), {steps} steps each:")
    print(f"  in-process                  {med['in_process_rate']:7.0f} steps/s  ({med['in_process_s']:.2f} s)")
    print(f"  ROS graph, steady state     {med['ros_rate']:7.0f} steps/s  ({med['ros_s']:.2f} s)")
    print(f"  ROS graph, start-up incl.   {med['ros_end_to_end_rate']:7.0f} steps/s  ({med['ros_end_to_end_s']:.2f} s)")
    print(f"  ratio, steady state         {med['ratio']:7.2f}  {spread(rows, 'ratio')}")
    print(f"  ratio, start-up included    {med['ratio_end_to_end']:7.2f}  {spread(rows, 'ratio_end_to_end')}")
    print(f"  bag                         {med['bag_bytes'] / 1e6:7.2f} MB "
          f"({med['bag_bytes'] / steps:.0f} bytes/step), read back in {med['decode_s']:.2f} s "
          f"({steps / med['decode_s']:.0f} steps/s)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "levels": levels, "episodes_per_level": args.episodes, "seed_start": args.seed_start,
            "expert_budget": args.expert_budget, "repeats": rows, "medians": med,
            "cpus": os.cpu_count(), "python": platform.python_version(),
            "rmw": get_rmw_implementation_identifier(),
        }, indent=2) + "\n")
        print(f"  figures written to {args.json}")
    if args.keep:
        print(f"  bags and logs kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)
    print(f"ratio (ROS graph / in-process, median of {n}): {med['ratio']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
