"""Issue 37's eval-level ceiling from oracle_seeds.sh's outputs: the look-ahead oracle over each training
seed's library beside p and the BC of the same seed index, on the same episodes of Table 1's levels.

    ./last run python docs/results/skills37/oracle_table.py runs/seeds37 [--save docs/results/skills37/seeds]
    ./last run python docs/results/skills37/oracle_table.py docs/results/skills37/seeds    (from the saved files)

`--save` writes each finished seed's episodes (method, level, seed, success, steps: what the tables need) as
last<seed>_oracle_episodes.csv, with its table.md, paired.md and oracle.json, into the folder given.

Per training seed: p, BC and the oracle (average over the levels, 95% intervals over episodes), and the
oracle's paired differences to p and to BC. Then each over the seeds (the hierarchical bootstrap of
last_ros.evaluate.results) and per level. Seeds whose oracle has not finished are left out, and said.
"""

import csv
import json
import shutil
import sys
from pathlib import Path

from last_ros.envs.levels import EVAL_LEVELS
from last_ros.evaluate.report import short
from last_ros.evaluate.results import cell, from_rows, paired_difference, summarise, table1


FIELDS = ("method", "level", "seed", "success", "steps")


def episodes(root: Path, s: int) -> list[dict] | None:
    """Seed s's oracle, p and BC episodes: from the run's folder, or from a saved csv."""
    path = root / f"last{s}.oracle" / "oracle" / "episodes.jsonl"
    if path.exists():
        return [json.loads(line) for line in path.open()]
    saved = root / f"last{s}_oracle_episodes.csv"
    if saved.exists():
        return [{**r, "seed": int(r["seed"]), "success": r["success"] == "True", "steps": int(r["steps"])}
                for r in csv.DictReader(saved.open())]
    return None


def save(root: Path, s: int, rows: list[dict], to: Path) -> None:
    to.mkdir(parents=True, exist_ok=True)
    with (to / f"last{s}_oracle_episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    for name in ("table.md", "paired.md", "oracle.json"):
        shutil.copy(root / f"last{s}.oracle" / "oracle" / name, to / f"last{s}_oracle_{name}")


def main(root: Path, to: Path | None = None) -> None:
    levels = list(EVAL_LEVELS)
    runs, missing = {}, []
    for s in range(5):
        rows = episodes(root, s)
        if rows is None:
            missing.append(s)
            continue
        if to is not None and (root / f"last{s}.oracle").exists():
            save(root, s, rows, to)
        by = {}
        for r in rows:
            kind = "oracle" if r["method"].endswith("oracle") else "p" if r["method"].endswith(" p") else "bc"
            by.setdefault(kind, []).append(r)
        runs[s] = {kind: from_rows(kind, [rs], levels) for kind, rs in by.items()}
    if not runs:
        print(f"no finished oracle under {root}")
        return
    n = {len(m["oracle"].successes[0][levels[0]]) for m in runs.values()}
    print(f"episodes per level: {', '.join(map(str, sorted(n)))}\n")
    print("| training seed | p | BC | oracle | oracle - p, paired | oracle - BC, paired |")
    print("|---|---|---|---|---|---|")
    for s, m in runs.items():
        o, p, b = m["oracle"], m["p"], m["bc"]
        print(f"| {s} | {cell(summarise(p, levels)['avg'])} | {cell(summarise(b, levels)['avg'])} | "
              f"{cell(summarise(o, levels)['avg'])} | {cell(paired_difference(o, p, levels)['avg'], sign=True, digits=1)} "
              f"| {cell(paired_difference(o, b, levels)['avg'], sign=True, digits=1)} |")
    seeds = list(runs)
    pooled = {kind: from_rows(kind, [], levels) for kind in ("oracle", "p", "bc")}
    for kind in pooled:
        pooled[kind].successes = [runs[s][kind].successes[0] for s in seeds]
    print()
    print(table1([(f"{kind}", len(seeds), summarise(pooled[kind], levels)) for kind in ("p", "bc", "oracle")], levels))
    print()
    print("| paired over seeds and episodes | " + " | ".join(short(lv) for lv in levels) + " | avg |")
    print("|---|" + "---|" * (len(levels) + 1))
    for other in ("p", "bc"):
        diff = paired_difference(pooled["oracle"], pooled[other], levels, same_seeds=True)
        print(f"| oracle - {other} | " + " | ".join(cell(diff[c], sign=True, digits=1) for c in [*levels, "avg"]) + " |")
    if missing:
        print(f"\nseeds whose oracle has not finished: {missing}")


if __name__ == "__main__":
    args = sys.argv[1:]
    to = Path(args[args.index("--save") + 1]) if "--save" in args else None
    main(Path(args[0] if args and args[0] != "--save" else "runs/seeds37"), to)
