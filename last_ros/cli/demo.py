"""last-demo: the pipeline on a small default, end to end through the nodes.

1. record expert demonstrations through env_bridge and recorder (last-record)
2. segment them with the offline rules (last-segment)
3. train LAST and BC on them (last-train; resumes, so a finished run only reports)
4. evaluate both zero-shot on the five evaluation levels through the live
   nodes, env_bridge + skill_node + policy_node + recorder (last-eval),
   beside the pretrained LAST and BC of pretrained/ (trained on the default
   set), film the pretrained LAST's first success and first failure (last-video), and print the table
   beside the paper's

Each stage reuses what an earlier run left in --out, so a second run is quick;
delete the folder to start over. The settings are kept in --out/demo.json: a run
that asks for other data or training than the folder holds is refused, naming
the settings that differ; other evaluation settings evaluate anew.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from ..envs.levels import TRAIN_SEED_START
from ..evaluate.config import EvalConfig
from ..options import add_dataclass_options, dataclass_from_args, differences, option
from .record import DEMO_EPISODES, DEMO_LEVELS, DEMO_WORKERS


@dataclass
class DemoConfig:
    out: Path = option(Path("runs/demo"), "folder of every stage's output (reused by the next run)")
    levels: list[str] = option(list(DEMO_LEVELS), "training levels")
    episodes: int = option(DEMO_EPISODES, "demonstrations per level")
    workers: int = option(DEMO_WORKERS, "bridge+recorder pairs side by side")
    epochs: int = option(20, "training epochs")
    lam: float = option(1e-4, "LAST's lambda here: on 60 demonstrations the paper's 0.1, and 0.01, merge every piece "
                              "into one skill; 1e-4 keeps 2-3 (seeds 0-2)", flag="--lambda")
    eval_episodes: int = option(5, "evaluation episodes per level")
    eval_max_steps: int = option(128, "step limit of an evaluation episode (0: each level's own, up to 2,880)")
    pretrained: bool = option(True, "evaluate pretrained/'s LAST and BC beside the demo's own, and film the LAST's "
                                    "first success and first failure")


# The checkout's pretrained/ (the package's files are symlinks into it under colcon's --symlink-install).
PRETRAINED = Path(__file__).resolve().parents[2] / "pretrained"


def main(argv=None) -> int:
    from ..runs import Stopped

    try:
        return _run(argv)
    except Stopped as exc:  # a stage that could not finish (its own subclass), what it kept kept
        print(f"last-demo: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:  # every stage has stopped its nodes and kept its work by then
        from ..nodes.processes import interrupted_status

        print("last-demo: interrupted; the same command goes on from what is kept", file=sys.stderr)
        return interrupted_status()


def _run(argv=None) -> int:
    from ..nodes.processes import stop_on_signals

    stop_on_signals()  # SIGTERM and SIGHUP end it as Ctrl-C does, its nodes stopped, from here on
    ap = argparse.ArgumentParser(prog="last-demo", description=__doc__.split("\n\n")[0])
    add_dataclass_options(ap, DemoConfig)
    args = dataclass_from_args(DemoConfig, ap.parse_args(argv))
    from ..envs.babyai import check_levels

    try:  # before anything is started or written: a mistyped level leaves nothing behind
        levels = check_levels(args.levels)
    except ValueError as exc:
        print(f"last-demo: {exc}", file=sys.stderr)
        return 2
    bags = args.out / "bags"
    refused = settings_problem(args, levels)
    if refused:
        print(f"last-demo: {refused}", file=sys.stderr)
        return 2

    print(f"== 1. demonstrations ({len(levels)} levels x {args.episodes}) ==")
    from ..nodes.recording import SETTINGS, RecordConfig, run as record, summary

    if any(bags.rglob("*.mcap")) and not (bags / SETTINGS).is_file():  # a demo from before record.json
        print(f"reusing the recording in {bags} (delete it to record anew)")
        print(summary(bags, 0.0, [])[0].split("\nspeed")[0])
    else:  # a new recording, or the rest of one a stop cut short (nothing more if it is whole)
        done = record(RecordConfig(levels=list(levels), episodes=args.episodes, workers=args.workers, out=str(bags),
                                   seed_start=TRAIN_SEED_START))
        print(done.lines())
        if done.status:  # 130: interrupted, said as it stopped
            if done.status != 130:
                logs = bags / "logs"
                print(f"last-demo: {done.warning() or f'the recording failed (its logs: {logs})'}", file=sys.stderr)
            return done.status

    print("\n== 2. initial segmentation (rules) ==")
    from ..segment.config import SegmentConfig
    from ..data.segmenting import run as segment_bags

    print(segment_bags(SegmentConfig(bags=[str(bags)])).lines())
    from ..data import load_trajectories
    from ..plots import plot_segments, segment_rows

    trajs = load_trajectories(bags, segmentation="rules")
    shown = [next(t for t in trajs if t.provenance.level == lv) for lv in levels
             if any(t.provenance.level == lv for t in trajs)]
    png = plot_segments([segment_rows(t, f"{t.provenance.level[7:-3]}: {t.goal}") for t in shown],
                        args.out / "segmentation.png", "initial segmentation (rules): one demonstration per level")

    from ..tvi.config import TrainConfig
    from . import train

    runs = {"last": args.out / "last", "bc": args.out / "bc"}
    for name, out in runs.items():
        print(f"\n== 3. {'temporal variational inference (LAST' if name == 'last' else 'behaviour cloning (BC'}, "
              f"{args.epochs} epochs) ==")
        cfg = TrainConfig(bags=[str(bags)], method=name, out=str(out), epochs=args.epochs, K=20, batch_size=8,
                          **({"lam": args.lam} if name == "last" else {}))
        status = train.run(cfg, progress=False)
        if status:
            return status

    evaluated = dict(runs)
    if args.pretrained and (PRETRAINED / "last.pt").is_file():
        evaluated.update({f"pretrained-{m}": PRETRAINED / f"{m}.pt" for m in ("last", "bc")})
    elif args.pretrained:
        print(f"(no {PRETRAINED}: only the demo's own models are evaluated)")
    print(f"\n== 4. zero-shot evaluation through the nodes ({args.eval_episodes} episodes per level) ==")
    status, table = evaluate(evaluated, args.out / "eval", args.eval_episodes, args.eval_max_steps,
                             args.out / "demo.json")
    if status:
        return status
    films = []
    if "pretrained-last" in evaluated:
        from ..evaluate.config import VideoConfig
        from ..evaluate.video import run as make_films

        folder = args.out / "videos"  # removed with the evaluation it films
        if not any(folder.glob("*.mp4")):
            # its first success and its first failure, each said as such (never one chosen by outcome silently)
            print(make_films(VideoConfig(bags=[str(args.out / "eval" / "bags" / "pretrained-last")],
                                         first_of=["success", "failure"], max_steps=args.eval_max_steps,
                                         out=folder, checkpoint=str(evaluated["pretrained-last"])),
                             progress=False).lines())
        films = sorted(folder.glob("*.mp4"))

    print("\n== summary ==")
    print(f"{'stage':<24} {'output'}")
    print(f"{'demonstrations':<24} {bags}/ ({len(trajs)} episodes, {sum(map(len, trajs))} steps)")
    print(f"{'segmentation (rules)':<24} {bags}/*/segmentation/rules.jsonl, picture {png}")
    for name, out in runs.items():
        print(f"{name.upper():<24} {out / 'checkpoint.pt'}, pictures {out}/*.png")
    print(f"{'evaluation':<24} {args.out / 'eval'}/ (table.md, episodes.jsonl, bags/, pictures)")
    for film in films:
        outcome = "success" if film.stem.endswith("_success") else "failure"
        print(f"{'video (first ' + outcome + ')':<24} {film}")
    print("\n" + table)
    print(f"\nlast, bc: trained here on {len(trajs)} demonstrations for {args.epochs} epochs, a check that the "
          "pipeline runs, not a result." + (" pretrained-last, pretrained-bc: pretrained/ (82 training levels x 50 "
                                            "demonstrations; their figures on 100 episodes per level: "
                                            "pretrained/README.md)." if films else ""))
    return 0


DATA = ("levels", "episodes", "workers", "epochs", "lam")  # what the recording and the training depend on


def settings_problem(args: DemoConfig, levels: list[str]) -> str:
    """Why this run cannot reuse --out ("" if it can), recording its settings there when it can. A folder
    from before demo.json is judged by its recording: the levels and episodes per level it holds."""
    asked = {"levels": levels, "episodes": args.episodes, "workers": args.workers, "epochs": args.epochs,
             "lam": args.lam, "eval_episodes": args.eval_episodes, "eval_max_steps": args.eval_max_steps}
    path, bags = args.out / "demo.json", args.out / "bags"
    there = {"lam": 0.1, **json.loads(path.read_text())} if path.is_file() else None  # earlier demos: the default
    if there is None and bags.exists() and any(bags.rglob("*.mcap")):
        from ..data import load_trajectories

        held = Counter(t.provenance.level for t in load_trajectories(bags))
        there = {**asked, "levels": sorted(held), "episodes": max(held.values())} if held else None
        if there is not None and sorted(levels) == there["levels"] and set(held.values()) == {args.episodes}:
            there["levels"] = levels  # the same recording, in the order asked
    if there is not None:
        differ = differences(there, asked, DATA)
        if differ:
            return (f"{args.out} holds a demo made with other settings ({'; '.join(differ)}); delete it to start "
                    "over, or give another --out")
    if not path.is_file() or json.loads(path.read_text()) != asked:  # rewritten only when it changes
        args.out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(asked, indent=1) + "\n")
    return ""


def evaluate(runs: dict, out: Path, episodes: int, max_steps: int, settings: Path) -> tuple[int, str]:
    """last-eval of the runs ({label: checkpoint or its folder}) through the nodes, or the stored result if
    it is of the same runs and newer than every checkpoint and than the settings (demo.json, rewritten when
    they change: other evaluation settings evaluate anew)."""
    from ..envs.levels import EVAL_LEVELS
    from ..evaluate.report import plain_table, read_jsonl, summarise
    from ..models.checkpoint import checkpoint_file

    stored = out / "episodes.jsonl"
    newest = max([checkpoint_file(c).stat().st_mtime for c in runs.values()] + [settings.stat().st_mtime])
    same = stored.is_file() and {r.method for r in read_jsonl(stored)} == set(runs)
    if same and stored.stat().st_mtime > newest:
        print(f"reusing the evaluation in {out} (delete it to evaluate anew)")
    else:
        from ..evaluate.zero_shot import run as zero_shot

        shutil.rmtree(out, ignore_errors=True)  # derived from the checkpoints, which are newer
        shutil.rmtree(out.parent / "videos", ignore_errors=True)  # filmed from its bags
        cfg = EvalConfig(checkpoints=list(map(str, runs.values())), episodes=episodes, out=out, max_steps=max_steps,
                         labels=list(runs))
        try:
            cfg.check()
        except ValueError as exc:
            print(f"last-demo: {exc}", file=sys.stderr)
            return 2, ""
        result = zero_shot(cfg, progress=False)
        print(result.lines())
        if result.status:
            print(f"last-demo: {result.warning() or 'episodes missing (see the logs)'}", file=sys.stderr)
            return result.status, ""
    return 0, plain_table(summarise(read_jsonl(stored), list(EVAL_LEVELS)), list(EVAL_LEVELS))


if __name__ == "__main__":
    sys.exit(main())
