"""Issue 37's five-seed comparison from seeds.sh's outputs: the chosen library against BC on Table 1's levels.

    ./last run python docs/results/skills37/seeds.py runs/seeds37

Per training seed: p's zero-shot success (last-eval, 100 episodes per level), BC's with the same seed index,
the difference paired on the same episodes, and the library's kept skills and steerability (validation
demonstrations). Then each method over its seeds and the paired difference over seeds and episodes (the
hierarchical bootstrap of last_ros.evaluate.results). Seeds whose files are missing are left out, and said.
"""

import json
import sys
from pathlib import Path

from last_ros.envs.levels import EVAL_LEVELS
from last_ros.evaluate.report import short
from last_ros.evaluate.results import cell, from_rows, paired_difference, summarise, table1


def rows(folder: Path) -> list[dict] | None:
    path = folder / "episodes.jsonl"
    return [json.loads(line) for line in path.open()] if path.exists() else None


def main(root: Path) -> None:
    levels = list(EVAL_LEVELS)
    last, bc, kept = {}, {}, {}
    for s in range(5):
        last[s], bc[s] = rows(root / f"last{s}.eval"), rows(root / f"bc{s}.eval")
        steer = root / f"last{s}.skills" / "steer.json"
        kept[s] = json.loads(steer.read_text()) if steer.exists() else None
    seeds = [s for s in range(5) if last[s] and bc[s]]
    missing = [s for s in range(5) if s not in seeds]
    print("| seed | LAST (p) | BC | LAST - BC, paired | kept skills | NMI(skill; event kind) | choice changes "
          "the event kind | the pose |")
    print("|---|---|---|---|---|---|---|---|")
    for s in seeds:
        a, b = from_rows("last", [last[s]], levels), from_rows("bc", [bc[s]], levels)
        st = kept[s]
        steer = (f"{len(st['skills'])} | {st['nmi_kind']:.3f} | {st['differs_kind']:.0%} | "
                 f"{st.get('differs_pose', 0):.0%}") if st else " | | |"
        print(f"| {s} | {cell(summarise(a, levels)['avg'])} | {cell(summarise(b, levels)['avg'])} | "
              f"{cell(paired_difference(a, b, levels)['avg'], sign=True, digits=1)} | {steer} |")
    if not seeds:
        return
    a = from_rows("last", [last[s] for s in seeds], levels)
    b = from_rows("bc", [bc[s] for s in seeds], levels)
    print()
    print(table1([("last (p)", len(seeds), summarise(a, levels)), ("bc", len(seeds), summarise(b, levels))], levels))
    diff = paired_difference(a, b, levels)
    print()
    print("| LAST - BC, paired over seeds and episodes | " + " | ".join(short(lv) for lv in levels) + " | avg |")
    print("|---|" + "---|" * (len(levels) + 1))
    print("| | " + " | ".join(cell(diff[c], sign=True, digits=1) for c in [*levels, "avg"]) + " |")
    if missing:
        print(f"\nseeds without both evaluations yet: {missing}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/seeds37"))
