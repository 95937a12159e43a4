"""last-demo's work: the pipeline on a small default, end to end through the nodes, as one call
(run(DemoConfig) -> Demo; cli/demo.py parses, runs and prints).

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

import json
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from ..envs.levels import TRAIN_SEED_START
from ..evaluate.config import EvalConfig
from ..options import differences
from ..runs import Stopped
from .config import DemoConfig

# The checkout's pretrained/ (the package's files are symlinks into it under colcon's --symlink-install).
PRETRAINED = Path(__file__).resolve().parents[2] / "pretrained"
DATA = ("levels", "episodes", "workers", "epochs", "lam")  # what the recording and the training depend on


class DemoStopped(Stopped):
    """A demo that could not go on: status 2, --out holds another demo's data or training; otherwise the
    status of the stage that failed, which said why. Every stage's work so far is kept."""


@dataclass
class Demo:
    cfg: DemoConfig
    episodes: int
    steps: int
    segmentation_png: Path
    runs: dict[str, Path]  # the demo's own trainings: name -> folder
    table: str  # the evaluation's, beside the paper's
    films: list[Path] = field(default_factory=list)

    def lines(self) -> str:
        """The closing summary: what each stage made and where, then the table."""
        out, bags = self.cfg.out, self.cfg.out / "bags"
        lines = ["== summary ==", f"{'stage':<24} {'output'}",
                 f"{'demonstrations':<24} {bags}/ ({self.episodes} episodes, {self.steps} steps)",
                 f"{'segmentation (rules)':<24} {bags}/*/segmentation/rules.jsonl, picture {self.segmentation_png}"]
        lines += [f"{name.upper():<24} {folder / 'checkpoint.pt'}, pictures {folder}/*.png"
                  for name, folder in self.runs.items()]
        lines.append(f"{'evaluation':<24} {out / 'eval'}/ (table.md, episodes.jsonl, bags/, pictures)")
        for film in self.films:
            outcome = "success" if film.stem.endswith("_success") else "failure"
            lines.append(f"{'video (first ' + outcome + ')':<24} {film}")
        lines += ["", self.table, "", f"last, bc: trained here on {self.episodes} demonstrations for {self.cfg.epochs} "
                  "epochs, a check that the pipeline runs, not a result."
                  + (" pretrained-last, pretrained-bc: pretrained/ (82 training levels x 50 demonstrations; their "
                     "figures on 100 episodes per level: pretrained/README.md)." if self.films else "")]
        return "\n".join(lines)


def run(cfg: DemoConfig, log=print) -> Demo:
    """Every stage in turn, each said as it goes (`log`) and each reusing what an earlier run left in --out.
    ValueError for a level that is not one (nothing written); DemoStopped, or the Stopped of the stage that
    failed, with every stage's work kept; KeyboardInterrupt once every node a stage started is stopped."""
    from ..envs.babyai import check_levels

    cfg.check()
    levels = check_levels(cfg.levels)
    bags = cfg.out / "bags"
    refused = settings_problem(cfg, levels)
    if refused:
        raise DemoStopped(refused, 2)

    log(f"== 1. demonstrations ({len(levels)} levels x {cfg.episodes}) ==")
    from ..nodes.config import SETTINGS, RecordConfig
    from ..nodes.recording import run as record, summary

    if any(bags.rglob("*.mcap")) and not (bags / SETTINGS).is_file():  # a demo from before record.json
        log(f"reusing the recording in {bags} (delete it to record anew)")
        log(summary(bags, 0.0, [])[0].split("\nspeed")[0])
    else:  # a new recording, or the rest of one a stop cut short (nothing more if it is whole)
        done = record(RecordConfig(levels=list(levels), episodes=cfg.episodes, workers=cfg.workers, out=str(bags),
                                   seed_start=TRAIN_SEED_START))
        log(done.lines())
        if done.status == 130:  # a signal: the recording stopped its nodes and kept its episodes
            raise KeyboardInterrupt
        if done.status:
            raise DemoStopped(done.warning() or f"the recording failed (its logs: {bags / 'logs'})", done.status)

    log("\n== 2. initial segmentation (rules) ==")
    from ..data import load_trajectories
    from ..data.segmenting import run as segment_bags
    from ..plots import plot_segments, segment_rows
    from ..segment.config import SegmentConfig

    log(segment_bags(SegmentConfig(bags=[str(bags)])).lines())
    trajs = load_trajectories(bags, segmentation="rules")
    shown = [next(t for t in trajs if t.provenance.level == lv) for lv in levels
             if any(t.provenance.level == lv for t in trajs)]
    png = plot_segments([segment_rows(t, f"{t.provenance.level[7:-3]}: {t.goal}") for t in shown],
                        cfg.out / "segmentation.png", "initial segmentation (rules): one demonstration per level")

    from ..tvi.config import TrainConfig
    from ..tvi.training import run as train

    runs = {"last": cfg.out / "last", "bc": cfg.out / "bc"}
    for name, out in runs.items():
        log(f"\n== 3. {'temporal variational inference (LAST' if name == 'last' else 'behaviour cloning (BC'}, "
            f"{cfg.epochs} epochs) ==")
        log(train(TrainConfig(bags=[str(bags)], method=name, out=str(out), epochs=cfg.epochs, K=20, batch_size=8,
                              **({"lam": cfg.lam} if name == "last" else {})), progress=False).lines())

    evaluated = dict(runs)
    if cfg.pretrained and (PRETRAINED / "last.pt").is_file():
        evaluated.update({f"pretrained-{m}": PRETRAINED / f"{m}.pt" for m in ("last", "bc")})
    elif cfg.pretrained:
        log(f"(no {PRETRAINED}: only the demo's own models are evaluated)")
    log(f"\n== 4. zero-shot evaluation through the nodes ({cfg.eval_episodes} episodes per level) ==")
    table = evaluate(evaluated, cfg.out / "eval", cfg.eval_episodes, cfg.eval_max_steps, cfg.out / "demo.json", log)
    films = []
    if "pretrained-last" in evaluated:
        from ..evaluate.config import VideoConfig
        from ..evaluate.video import run as make_films

        folder = cfg.out / "videos"  # removed with the evaluation it films
        if not any(folder.glob("*.mp4")):
            # its first success and its first failure, each said as such (never one chosen by outcome silently)
            log(make_films(VideoConfig(bags=[str(cfg.out / "eval" / "bags" / "pretrained-last")],
                                       first_of=["success", "failure"], max_steps=cfg.eval_max_steps,
                                       out=folder, checkpoint=str(evaluated["pretrained-last"])),
                           progress=False).lines())
        films = sorted(folder.glob("*.mp4"))
    log("")
    return Demo(cfg, len(trajs), sum(map(len, trajs)), png, runs, table, films)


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


def evaluate(runs: dict, out: Path, episodes: int, max_steps: int, settings: Path, log=print) -> str:
    """last-eval of the runs ({label: checkpoint or its folder}) through the nodes, or the stored result if
    it is of the same runs and newer than every checkpoint and than the settings (demo.json, rewritten when
    they change: other evaluation settings evaluate anew); the table. EvalStopped, or DemoStopped with the
    evaluation's status where episodes are missing."""
    from ..envs.levels import EVAL_LEVELS
    from ..evaluate.report import plain_table, read_jsonl, summarise
    from ..models.checkpoint import checkpoint_file

    stored = out / "episodes.jsonl"
    newest = max([checkpoint_file(c).stat().st_mtime for c in runs.values()] + [settings.stat().st_mtime])
    same = stored.is_file() and {r.method for r in read_jsonl(stored)} == set(runs)
    if same and stored.stat().st_mtime > newest:
        log(f"reusing the evaluation in {out} (delete it to evaluate anew)")
    else:
        from ..evaluate.zero_shot import run as zero_shot

        shutil.rmtree(out, ignore_errors=True)  # derived from the checkpoints, which are newer
        shutil.rmtree(out.parent / "videos", ignore_errors=True)  # filmed from its bags
        cfg = EvalConfig(checkpoints=list(map(str, runs.values())), episodes=episodes, out=out, max_steps=max_steps,
                         labels=list(runs))
        result = zero_shot(cfg, progress=False)
        log(result.lines())
        if result.status:
            raise DemoStopped(result.warning() or "episodes missing (see the logs)", result.status)
    return plain_table(summarise(read_jsonl(stored), list(EVAL_LEVELS)), list(EVAL_LEVELS))
