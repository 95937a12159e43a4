"""Issue 37's variant table from run.sh's outputs, and the choice rule applied to it.

    ./last run python docs/results/skills37/table.py runs/v37

Per variant: validation success (last-eval, 30 episodes per level), kept skills, steerability (NMI and
the share of start states where the choice changes the event kind) and the oracle ceiling beside p
(last-skills --oracle, 15 episodes per level). The rule (fixed before any variant ran): among the
variants within 3 points of the best validation success, the highest oracle ceiling; ties, the higher NMI.
"""

import csv
import json
import sys
from pathlib import Path


def mean_success(table: Path, model: str | None = None) -> float | None:
    if not table.exists():
        return None
    rows = [r for r in csv.DictReader(table.open()) if model is None or r["model"] == model]
    return 100 * sum(float(r["success"]) for r in rows) / len(rows) if rows else None


def verdict(steer: dict) -> str:
    """steer.summarise's rule, from the stored kinds: commonest events other than none must differ."""
    commonest = {max(((k, n) for k, n in r["kinds"].items() if k != "none"), key=lambda kv: (kv[1], kv[0]),
                     default=("none", 0))[0] for r in steer["skills"]}
    return "yes" if len(commonest) > 1 and steer["nmi_kind"] >= 0.1 else "no"


def main(root: Path) -> None:
    rows = []
    for val in sorted(root.glob("*.val")):
        name = val.name.removesuffix(".val")
        base = name.split("-min")[0]
        steer_path = root / f"{base}.skills" / "steer.json"
        steer = json.loads(steer_path.read_text()) if steer_path.exists() else None
        oracle = root / f"{base}.skills" / "oracle" / "table.csv"
        models = sorted({r["model"] for r in csv.DictReader(oracle.open())}) if oracle.exists() else []
        ceiling = mean_success(oracle, next((m for m in models if m.endswith("oracle")), None)) if models else None
        p = mean_success(oracle, next((m for m in models if m.endswith(" p")), None)) if models else None
        rows.append({"variant": name, "val": mean_success(val / "table.csv"),
                     "kept": len(steer["skills"]) if steer else None, "nmi": steer["nmi_kind"] if steer else None,
                     "differs": steer["differs_kind"] if steer else None,
                     "steerable": verdict(steer) if steer else "", "p": p, "oracle": ceiling})
    fmt = lambda x, d=1: "" if x is None else f"{x:.{d}f}"  # noqa: E731
    print("| variant | validation success | kept skills | NMI(skill; event kind) | choice changes the event kind "
          "| steerable | p (oracle's episodes) | oracle ceiling |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {fmt(r['val'])} | {r['kept'] or ''} | {fmt(r['nmi'], 3)} | "
              f"{'' if r['differs'] is None else format(r['differs'], '.0%')} "
              f"| {r['steerable']} | {fmt(r['p'])} | {fmt(r['oracle'])} |")
    valued = [r for r in rows if r["val"] is not None]
    if valued:
        best = max(r["val"] for r in valued)
        near = [r for r in valued if r["val"] >= best - 3]
        names = ", ".join(r["variant"] for r in near)
        if len(near) == 1:
            print(f"\nbest validation success {best:.1f}; within 3 points: {names} only: chosen")
        elif any(r["oracle"] is None for r in near):
            print(f"\nbest validation success {best:.1f}; within 3 points: {names}; an oracle ceiling is missing")
        else:
            chosen = max(near, key=lambda r: (r["oracle"], r["nmi"] or 0))
            print(f"\nbest validation success {best:.1f}; within 3 points: {names}; chosen by the oracle ceiling: "
                  f"{chosen['variant']}")


def macro_rows(root: Path) -> None:
    """The reference: the same oracle over fixed action macros (last-skills --macros) beside the oracle over
    the library's own skills, paired on the same validation episodes."""
    from last_ros.evaluate.results import cell, from_rows, paired_difference
    from last_ros.experiment.config import VAL_LEVELS

    def run(path: Path, suffix: str):
        rows = [json.loads(line) for line in path.open()] if path.exists() else []
        return [r for r in rows if r["method"].endswith(suffix)]

    lines = []
    for folder in sorted(root.glob("*.macros")):
        base = folder.name.removesuffix(".macros")
        macros, skills = run(folder / "oracle" / "episodes.jsonl", "macro oracle"), \
            run(root / f"{base}.skills" / "oracle" / "episodes.jsonl", " oracle")
        if macros and skills:
            a, b = from_rows("macros", [macros], VAL_LEVELS), from_rows("skills", [skills], VAL_LEVELS)
            mean = lambda m: 100 * sum(m.successes[0][lv].mean() for lv in VAL_LEVELS) / len(VAL_LEVELS)  # noqa: E731
            lines.append(f"| {base} | {mean(a):.1f} | {mean(b):.1f} | "
                         f"{cell(paired_difference(a, b, VAL_LEVELS)['avg'], sign=True, digits=1)} |")
    if lines:
        print("\n| library | oracle over fixed macros | oracle over its skills | macros - skills, paired |")
        print("|---|---|---|---|")
        print("\n".join(lines))


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/v37"))
    macro_rows(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/v37"))
