"""The settings of step 3's commands: a zero-shot evaluation (last-eval's options, and what the experiment's
plan runs it with), the measures of a skill library (last-skills) and the films of recorded episodes
(last-video), and a checkpoint exported as weights only (last-export)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..envs.levels import EVAL_LEVELS
from ..options import option


@dataclass
class EvalConfig:
    checkpoints: list[str] = option([], "checkpoint.pt files, or last-train output folders", positional=True,
                                    required=True)
    levels: list[str] = option(list(EVAL_LEVELS), "BabyAI ids (default: Table 1's)")
    episodes: int = option(100, "episodes per level")
    first_episode: int = option(0, "the first episode of each level's seed block (0: the episodes every table "
                                   "uses; a later one gives unused episodes, for a second look at a choice)")
    in_process: bool = option(False, "batched in this process instead of through the nodes")
    workers: int = option(0, "graph mode: node triplets side by side (0: one); in-process: processes side by side "
                             "(0: one per core, each with at least 100 episodes to play)")
    batch: int = option(32, "environments stepped at once (in-process)")
    max_steps: int = option(0, "step limit per episode (0: each level's own)")
    sample: bool = option(False, "sample skills and actions instead of the most likely")
    window: int = option(0, "causal attention span in steps (0: the checkpoint's)")
    device: str = option("cpu", "torch device: cpu, cuda, cuda:1, ...")
    threads: int = option(1, "torch threads in-process (1: a step of a small net gains nothing from more)")
    action_timeout: float = option(30.0, "graph mode: an episode whose action takes longer ends truncated "
                                         "(seconds)")
    skills: list[str] = option(["p"], "in-process: skill probes, each a row of the table: p (p's own choice), "
                                      "fixed (each kept skill in turn, held for the whole episode), random (a "
                                      "uniformly random kept skill at p's boundaries), shuffled (p's choice "
                                      "through a permutation of the kept skills drawn per episode)")
    min_skill_steps: int = option(0, "in-process: skills that last, p's terminations ignored until the skill in "
                                     "force has run this many steps (0: p decides every step)")
    labels: list[str] = option([], "names of the checkpoints in the tables (none: their methods)")
    namespace: str = option("", "graph mode: the teams' namespace, <namespace>/w<i>, for a viewer or a Foxglove "
                                "layout (empty: a new /e<id> per run; run ids keep runs apart either way)")
    render: bool = option(False, "graph mode: the bridges publish each step's frame on <namespace>/w<i>/image")
    videos: int = option(0, "videos of this many episodes per level and checkpoint into --out/videos: the "
                            "lowest seeds, successes and failures as they come (never chosen by outcome)")
    pictures: bool = option(True, "success.png and each checkpoint's episode and skill-transition pictures (the "
                                  "tables and episodes.jsonl are written either way)")
    out: Path = option(Path("runs/eval"), "folder for the results (new or empty)")

    @property
    def probes(self) -> list[str]:
        return [x.strip() for x in self.skills if x.strip()]

    @property
    def label_names(self) -> list[str]:
        return [x.strip() for x in self.labels]

    def check(self) -> None:
        """ValueError (UnknownLevelError, a ValueError, for a level) naming the first setting that cannot work
        (as its command-line flag), before any checkpoint is read or node started."""
        from ..agent.hierarchy import SKILL_PROBES
        from ..envs.babyai import check_levels
        from ..envs.levels import eval_seeds
        from ..models.checkpoint import device_problem

        levels = check_levels(self.levels)
        if self.window < 0:
            raise ValueError(f"--window {self.window}: a number of steps >= 1, or 0 for the checkpoint's own")
        if self.episodes < 1 or self.workers < 0 or self.batch < 1 or self.max_steps < 0 or self.first_episode < 0:
            raise ValueError("--episodes and --batch must be >= 1, --workers, --max-steps and --first-episode >= 0")
        for lv in levels:
            try:
                eval_seeds(lv, self.episodes, self.first_episode)
            except ValueError as exc:
                raise ValueError(f"--first-episode {self.first_episode} --episodes {self.episodes}: {exc}") from None
        if self.namespace.strip("/"):
            from rclpy.exceptions import InvalidNamespaceException
            from rclpy.validate_namespace import validate_namespace

            try:
                validate_namespace("/" + self.namespace.strip("/"))
            except InvalidNamespaceException as exc:
                raise ValueError(f"--namespace {self.namespace!r}: {str(exc).splitlines()[0].rstrip(':')}") from None
        if not 0 < self.action_timeout < float("inf"):  # nan too: every wait has a bound
            raise ValueError(f"--action-timeout {self.action_timeout}: a number of seconds > 0")
        unknown = [x for x in self.probes if x not in SKILL_PROBES]
        if unknown:
            raise ValueError(f"--skills {','.join(map(repr, unknown))}: choose from {', '.join(SKILL_PROBES)}")
        if self.min_skill_steps < 0:
            raise ValueError(f"--min-skill-steps {self.min_skill_steps}: a number of steps >= 0")
        if self.min_skill_steps and not self.in_process:
            raise ValueError("--min-skill-steps: in-process only (add --in-process); skill_node terminates as p does")
        if self.probes != ["p"] and not self.in_process:
            raise ValueError("--skills: skill probes run in-process only (add --in-process); the nodes act as p chooses")
        if device_problem(self.device):
            raise ValueError(f"--device {self.device}: {device_problem(self.device)}")
        labels, checkpoints = self.label_names, len(self.checkpoints)
        if not checkpoints:
            raise ValueError("give at least one checkpoint")
        if labels and (len(labels) != checkpoints or len(set(labels)) != len(labels)):
            raise ValueError(f"--labels: {checkpoints} distinct names needed, one per checkpoint")
        if self.out.exists() and any(self.out.iterdir()):
            raise ValueError(f"--out {self.out} exists and is not empty; results are never overwritten")


@dataclass
class SkillsConfig:
    """last-skills: two measures of a skill library (evaluate/steer.py, evaluate/oracle.py) and its gallery."""

    checkpoint: str = option("", "a checkpoint.pt of a method with skills, or its last-train folder", positional=True)
    demos: list[str] = option([], "held-out demonstrations on validation levels (bag folders, segmented): the "
                                  "start states, and the gallery's segments")
    segmentation: str = option("", "the stored segmentation q reads (default: the run's own)")
    starts: int = option(200, "start states per level: q's segment starts, drawn with --seed where there are more")
    horizon: int = option(0, "H, the steps a skill is forced for (0: twice q's median segment length, at least 8)")
    seed: int = option(0, "draws the start states")
    oracle: bool = option(False, "also the look-ahead oracle's zero-shot success on --levels, beside p's (minutes "
                                 "to hours: every decision tries every kept skill)")
    levels: list[str] = option(list(EVAL_LEVELS), "oracle: levels (default: Table 1's)")
    episodes: int = option(100, "oracle: episodes per level, on last-eval's seeds")
    first_episode: int = option(0, "oracle: the first episode of each level's seed block")
    max_steps: int = option(0, "oracle: step limit per episode (0: each level's own)")
    baseline: str = option("", "oracle: a checkpoint (BC) played on the same episodes for comparison")
    macros: bool = option(False, "oracle: over fixed action macros in place of the kept skills (as many, at "
                                 "least 4: pick up, drop, toggle and the commonest action sequences of q's "
                                 "segments in --demos, at most H long; each played blind): how much of the ceiling "
                                 "is the look-ahead's own")
    gallery: bool = option(True, "an HTML page of the kept skills (gallery/index.html) with GIFs")
    workers: int = option(2, "oracle: processes side by side")
    batch: int = option(64, "forced rollouts stepped at once")
    out: Path = option(Path("runs/skills"), "folder for the results (new or empty)")
    resume: bool = option(False, "go on with a stopped run in --out: the oracle's finished episodes are kept, the "
                                 "rest is measured again (steerability is deterministic)")

    def check(self) -> None:
        """ValueError naming the first setting that cannot run; touches nothing."""
        from ..envs.babyai import check_levels
        from ..envs.levels import eval_seeds

        if not self.checkpoint:
            raise ValueError("give the checkpoint whose skills to measure")
        if not self.demos:
            raise ValueError("--demos: give the held-out demonstrations (bag folders) the start states come from")
        for d in self.demos:
            if not Path(d).exists():
                raise ValueError(f"--demos {d}: no such folder")
        if self.starts < 1 or self.episodes < 1 or self.workers < 1 or self.batch < 1:
            raise ValueError("--starts, --episodes, --workers and --batch must be >= 1")
        if self.horizon < 0 or self.max_steps < 0 or self.first_episode < 0:
            raise ValueError("--horizon, --max-steps and --first-episode must be >= 0")
        if self.macros and not self.oracle:
            raise ValueError("--macros: the macros replace the skills in the oracle; give --oracle too")
        if self.oracle:
            if not check_levels(self.levels):
                raise ValueError("--levels: give at least one level")
            for lv in self.levels:
                eval_seeds(lv, self.episodes, self.first_episode)
            if self.baseline and not Path(self.baseline).exists():
                raise ValueError(f"--baseline {self.baseline}: no such file")
        if self.out.exists() and any(self.out.iterdir()) and not self.resume:
            raise ValueError(f"--out {self.out} exists and is not empty; results are never overwritten (--resume "
                             "goes on with a stopped run there)")


@dataclass
class VideoConfig:
    """last-video's settings: which episodes of the bags, filmed how."""

    bags: list[str] = option([], "bag folders, .mcap files or folders of bags", positional=True, required=True)
    out: Path = option(Path("runs/videos"), "where the videos go")
    episodes: list = option([], "only these episode ids, as the recorder numbered them (default: every episode)",
                            item=int)
    limit: int = option(0, "at most this many videos (0: no limit)")
    first_of: list = option([], "film the first episode (in recording order) of each outcome named, success "
                            "and/or failure, each said as such; the films are chosen by outcome only when asked")
    max_seconds: float = option(60.0, "a film lasts at most about this long: a long episode plays faster (up to 30 "
                                "steps/s), then loses its middle to a marked cut, said in the output (0: no bound)")
    gif: bool = option(False, "animated GIFs instead of MP4s (for READMEs and issues)")
    fps: float = option(4.0, "steps per second")
    tile_size: int = option(16, "pixels per grid cell")
    max_steps: int = option(0, "the step limit the episodes were played under (last-eval --max-steps), which a "
                            "success's reward depends on; 0: each level's own")
    checkpoint: str = option("", "the checkpoint that drove the episodes: names its skills (the names stored at "
                             "training)")
    demos: list = option([], "with --checkpoint: name its skills from these demonstrations instead (a checkpoint "
                         "trained before names were stored)")

    @property
    def outcomes(self) -> list[str]:
        return [o.strip() for o in self.first_of if o.strip()]

    def check(self) -> None:
        """ValueError naming the first setting that cannot work, before any bag is read."""
        if not self.bags:
            raise ValueError("give at least one bag folder")
        if self.fps <= 0 or self.tile_size < 4 or self.limit < 0 or self.max_seconds < 0 or self.max_steps < 0:
            raise ValueError("--fps must be positive, --tile-size at least 4 and --limit, --max-seconds and "
                             "--max-steps not negative")
        outcomes = self.outcomes
        if any(o not in ("success", "failure") for o in outcomes) or len(set(outcomes)) < len(outcomes):
            raise ValueError(f"--first-of {','.join(self.first_of)!r}: success, failure or both")
        if self.demos and not self.checkpoint:
            raise ValueError("--demos labels a checkpoint's skills: give --checkpoint too")


@dataclass
class ExportConfig:
    checkpoint: str = option("", "a checkpoint.pt, or a last-train / last-rl output folder", positional=True)
    out: str = option("", "the weights-only file to write (never overwritten)", positional=True)
    demos: list[str] = option([], "the demonstrations it trained on: names its skills where the checkpoint holds none")

    def check(self) -> None:
        """ValueError naming what cannot work, before the checkpoint is read."""
        if not self.checkpoint or not self.out:
            raise ValueError("give the checkpoint and the file to write")
        if Path(self.out).exists():
            raise ValueError(f"{self.out} exists; never overwritten")
