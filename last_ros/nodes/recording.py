"""Step 0's work: expert demonstrations through bridge + recorder pairs into MCAP bags (last-record after
parsing, and the demo's and the experiment's recordings).

For each worker, an env_bridge (driver:=expert) and a recorder run as their own processes in namespace
/r<run>/w<i> (a run of its own, so that runs sharing a ROS graph never mix; the recorder keeps only its
bridge's run id); worker i takes seeds start+i, start+i+W, ... of every level, so workers never share a seed
and a skipped seed is replaced by the worker's next one. The same folder resumes a stopped recording; more
episodes or levels top it up (recording.resume_plan), so the result is what one run of the larger command
records.

    run(RecordConfig(levels=[...], episodes=50, out="data/demos")) -> Recorded   (RecordConfig: config.py)
"""

from __future__ import annotations

import json
import sys
import os
import time
import uuid
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

from ..options import differences
from ..outputs import hold
from ..progress import Progress
from ..runs import Stopped
from .config import SETTINGS, RecordConfig, read_settings


def account_path(out: Path, bag: str) -> Path:
    """Where the bridge that played the bag folder `out`/`bag` keeps its account (data/account.py)."""
    return out / "logs" / f"{bag}.account.jsonl"


def top_up(out: Path, there: dict, asked: dict) -> bool:
    """Whether `asked` tops up the recording `there` (record.json) holds: more episodes per level, more
    levels, or both, under its workers, first seed and bot budget. Worker w's episodes of a level are its
    seeds in order, so recording the next seeds of every level (and the new levels from the first seed)
    gives the recording one uninterrupted run of the larger command would have. ValueError for anything
    else: other settings, fewer episodes or levels (recorded data is never dropped)."""
    if differ := differences(there, asked, ["workers", "seed_start", "expert_budget"]):
        raise ValueError(f"{out} holds a recording made with other settings ({'; '.join(differ)}); give its "
                         "own settings to resume or top it up, or another --out")
    missing = [lv for lv in there["levels"] if lv not in asked["levels"]]
    if missing or asked["episodes"] < there["episodes"]:
        what = f"levels {', '.join(missing)}" if missing else f"{there['episodes']} episodes per level"
        raise ValueError(f"{out} holds a recording made with other settings ({what}, more than asked now); give at "
                         f"least its own (--episodes {there['episodes']} --levels {','.join(there['levels'])}) to "
                         "resume or top it up, or another --out")
    return asked["episodes"] > there["episodes"] or len(asked["levels"]) > len(there["levels"])


def resume_plan(out: Path, levels, episodes, workers, seed_start, expert_budget) -> tuple[list[dict], int, bool]:
    """What each worker still has to record, how many episodes earlier sittings recorded, and whether this
    sitting tops their recording up (top_up).

    Worker w plays seeds seed_start + w + workers * i of every level, in order, skipping those the bot
    cannot solve in its budget (deterministically: its budget is its own work). So a level it left
    unfinished resumes after the last seed it recorded there, and the episodes of all sittings together
    are those of one uninterrupted run. Every recorded episode is checked against that plan first:
    ValueError names one that does not belong, or settings other than the first sitting's."""
    from ..data import load_trajectories
    from ..data.account import audit

    asked = {"levels": list(levels), "episodes": episodes, "workers": workers, "seed_start": seed_start,
             "expert_budget": expert_budget}
    path = out / SETTINGS
    recorded = defaultdict(list)  # (worker, level) -> seeds
    grown = False
    if path.is_file():
        there = read_settings(path)
        grown = top_up(out, there, asked)
        seen, trajs = set(), load_trajectories(out) if any(out.rglob("*.mcap")) else []
        # each earlier sitting's bag against its bridge's account: a bag changed since is not resumed
        bags = defaultdict(list)
        for t in trajs:
            bags[Path(t.provenance.bag).parent.name].append(t)
        if problems := audit([(bag, ts, account_path(out, bag)) for bag, ts in sorted(bags.items())
                              if account_path(out, bag).is_file()], whole=False):
            raise ValueError(f"{out}: {problems}\nIt is not resumed: record it again (another --out)")
        for t in trajs:
            lv, seed, where = t.provenance.level, t.provenance.seed, f"{t.provenance.bag} episode {t.provenance.episode_id}"
            w = (seed - seed_start) % workers
            if lv not in levels or seed < seed_start or (lv, seed) in seen:
                why = "a level not asked for" if lv not in levels else "a seed below --seed-start" \
                    if seed < seed_start else "a second episode of that level and seed"
                raise ValueError(f"{where} ({lv} seed {seed}): {why}; this is not a recording of this command")
            seen.add((lv, seed))
            recorded[w, lv].append(seed)
        if asked != {k: there.get(k) for k in asked}:  # a top-up: what a later sitting resumes is the larger recording
            path.write_text(json.dumps({**asked, "asked_before": there.get("asked_before", []) + [
                {k: there[k] for k in ("levels", "episodes")}]}, indent=1) + "\n")
    else:
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(asked, indent=1) + "\n")
    plan = []
    for w in range(workers):
        n = episodes // workers + (w < episodes % workers)
        left = [(lv, n - len(recorded[w, lv]), max(recorded[w, lv]) + workers if recorded[w, lv] else seed_start + w)
                for lv in levels]
        too_many = [lv for lv, k, _ in left if k < 0]
        if too_many:
            raise ValueError(f"{out}: worker {w} recorded more than {n} episodes of {too_many[0]}; this is not a "
                             "recording of this command")
        left = [x for x in left if x[1] > 0]
        bag = next(f"w{w}" + (f"-{i}" if i > 1 else "") for i in range(1, 1000) if not (out / (f"w{w}" + (
            f"-{i}" if i > 1 else ""))).exists())  # a folder of its own per sitting: nothing overwritten
        plan.append({"levels": [lv for lv, _, _ in left], "episodes": [k for _, k, _ in left],
                     "seeds": [s for _, _, s in left], "bag": bag})
    return plan, sum(map(len, recorded.values())), grown


class RecordStopped(Stopped):
    """A recording that could not start: its folder held by another sitting, or holding a recording this
    one cannot resume (status 2). Nothing recorded is touched."""


@dataclass
class Recorded:
    summary: str  # the closing table, read back from the bags (every sitting's)
    recorded: int  # complete episodes in the bags
    asked: int
    status: int  # 0; 1 if a node failed, the recording disagrees with its bridges or episodes are missing; 130

    def lines(self) -> str:
        return self.summary

    def warning(self) -> str:
        return f"recorded {self.recorded} of the {self.asked} episodes asked for" if self.recorded < self.asked else ""


def run(cfg: RecordConfig, progress: bool = True) -> Recorded:
    """Record cfg (its check() first: RecordStopped, status 2) through bridge + recorder pairs, resuming or topping up what an earlier sitting
    of the same command recorded in cfg.out; progress and the nodes' errors are printed as they come. A
    signal stops every node with the recorded episodes kept (status 130)."""
    from ..data import load_trajectories
    from ..data.account import audit
    from .processes import RECORDED, NodeProcess, finish_pair, stop_after_interrupt, stop_on_signals

    try:
        cfg.check()
    except ValueError as exc:
        raise RecordStopped(str(exc), 2) from None
    levels, out, seed_start, expert_budget = cfg.levels_to_record(), Path(cfg.out), cfg.seed_start, cfg.expert_budget
    stop_on_signals()  # before the first node starts: a signal from here on stops every one of them
    episodes, workers = cfg.episodes, min(cfg.workers, cfg.episodes)
    try:
        # One sitting at a time, its nodes included: they inherit the lock, so a sitting started while a
        # killed one's nodes still close their bags is refused until they have (they stop once it is gone).
        held = hold(out, "last-record")
        plan, before, grown = resume_plan(out, levels, episodes, workers, seed_start, expert_budget)
    except ValueError as exc:
        raise RecordStopped(str(exc), 2) from None
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = {"ROS_LOG_DIR": str((logs / "ros").resolve())} if "ROS_LOG_DIR" not in os.environ else {}
    total = episodes * len(levels)
    if before >= total:  # nothing to record: no node is started
        print(f"reusing the recording in {out}: its {total} episodes are all there")
    elif before:
        print(f"{'topping up' if grown else 'resuming'} {out}: {before} of the {total} episodes recorded by earlier "
              f"sittings, {total - before} to go" + (" (the next seeds of each level; a new level from --seed-start)"
                                                     if grown else ""), file=sys.stderr)
    bar = Progress(total - before, "recording", "ep", progress)
    done = Counter()
    skipped: list[str] = []

    def recorder_line(w):
        def on(line):
            m = RECORDED.search(line)
            if m:
                bar.update(int(m.group(1)) - done[w])
                done[w] = int(m.group(1))
        return on

    def bridge_line(line):
        if "skipped seed:" in line:
            skipped.append(line.split("skipped seed: ", 1)[1])
            bar.set_postfix(skipped=len(skipped))
        if "[ERROR]" in line or "[FATAL]" in line:
            bar.write(line)

    pairs, started = [], []  # (worker, bridge, recorder) of each worker with episodes to record; every node started, for an interrupt
    t0 = time.perf_counter()
    sitting = uuid.uuid4().hex[:8]  # this run's own namespace and id: runs sharing a ROS graph never mix
    status = 0
    try:
        for w, todo in enumerate(plan):
            if not todo["levels"]:  # this worker's share is recorded
                continue
            ns, run_id = f"/r{sitting}/w{w}", f"{sitting}-w{w}"
            started.append(NodeProcess("recorder", ns, {"bag": str(out / todo["bag"]), "episodes": sum(todo["episodes"]),
                                                        "run_id": run_id}, logs / f"recorder_w{w}.log",
                                       recorder_line(w), env, pass_fds=(held.fileno(),)))
            started.append(NodeProcess("env_bridge", ns, {
                "driver": "expert", "levels": todo["levels"], "episodes": todo["episodes"], "seed": todo["seeds"],
                "seed_stride": workers, "expert_budget": expert_budget, "wait_for_subscribers": 1, "run_id": run_id,
                "account": str(account_path(out, todo["bag"])),
            }, logs / f"env_bridge_w{w}.log", bridge_line, env, pass_fds=(held.fileno(),)))
            pairs.append((w, started[-1], started[-2], todo["bag"]))
        for w, bridge, rec, _ in pairs:
            say = lambda text: bar.write(f"{text}; logs in {logs}")  # noqa: E731
            status = max(status, finish_pair(bridge, rec, lambda: done[w], say))
        # what was recorded against what the bridges played: a forged or lost message fails the sitting
        if problems := audit([(bag, load_trajectories(out / bag), account_path(out, bag))
                              for *_, bag in pairs if (out / bag).exists()]):
            bar.write(f"last-record: {problems}")
            status = max(status, 1)
    except KeyboardInterrupt:
        status = 130
        bar.write("interrupted: closing the bags (recorded episodes are kept)")
        stop_after_interrupt(started)
    finally:
        bar.close()
    text, recorded = summary(out, time.perf_counter() - t0, skipped, before)
    return Recorded(text, recorded, total, status or (1 if recorded < total else 0))



def summary(out: Path, wall: float, skipped: list[str], before: int = 0) -> tuple[str, int]:
    """The closing table, read back from the bags themselves (every sitting's), and the number of complete
    episodes; `before`: those earlier sittings recorded."""
    from ..data import BagError, DamagedBagWarning, ReadStats, load_trajectories

    stats = ReadStats()
    t = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", DamagedBagWarning)
            trajs = load_trajectories(out, stats)
    except BagError as exc:
        return f"\nnothing recorded: {exc}", 0
    damaged = [w for w in caught if issubclass(w.category, DamagedBagWarning)]
    for w in caught:
        if w not in damaged:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    decode = time.perf_counter() - t
    steps = sum(len(tr) for tr in trajs)
    per_level = Counter(tr.provenance.level for tr in trajs)
    wins = Counter(tr.provenance.level for tr in trajs if tr.success)
    size = sum(f.stat().st_size for f in out.rglob("*.mcap"))
    lines = [
        "",
        f"{'level':<34} {'episodes':>8} {'steps':>7} {'bot success':>11}",
    ]
    for lv in sorted(per_level):
        n = per_level[lv]
        s = sum(len(tr) for tr in trajs if tr.provenance.level == lv)
        lines.append(f"{lv:<34} {n:>8} {s:>7} {wins[lv] / n:>10.0%}")
    n = len(trajs)
    lines += [
        "",
        f"episodes   {n} complete ({stats.incomplete} unfinished dropped), {steps} steps, "
        f"bot success {sum(wins.values()) / max(n, 1):.1%}",
        f"speed      {steps / max(wall, 1e-9):.0f} recorded steps/s over {wall:.1f} s (start-up included)" if not before
        else f"this run   {n - before} episode(s) in {wall:.1f} s, after {before} recorded by earlier sittings"
        if n > before else f"this run   nothing to record: the {before} episodes were recorded by earlier sittings",
        f"skipped    {len(skipped)} seed(s)" + (": " + "; ".join(skipped[:5]) + (" ..." if len(skipped) > 5 else "")
                                                if skipped else ""),
        f"bags       {out}/ ({stats.files} file(s), {size / 1e6:.2f} MB; read back in {decode:.2f} s)",
    ] + [f"damaged    {w.message}" for w in damaged]  # a writer that stopped (a full disk, a kill): said, once each
    return "\n".join(lines), n
