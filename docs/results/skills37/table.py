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
    scored = [r for r in rows if r["val"] is not None and r["oracle"] is not None]
    if scored:
        best = max(r["val"] for r in scored)
        near = [r for r in scored if r["val"] >= best - 3]
        chosen = max(near, key=lambda r: (r["oracle"], r["nmi"] or 0))
        print(f"\nbest validation success {best:.1f}; within 3 points: {', '.join(r['variant'] for r in near)}; "
              f"chosen by the oracle ceiling: {chosen['variant']}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/v37"))
