"""last-rl's settings (step 4, online hierarchical RL): RLConfig, whose check() holds all of their validation,
and what --tune auto resolves to; and last-rl-report's, ReportConfig (report.py compares the runs)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..options import flag_of, option


@dataclass
class RLConfig:
    checkpoint: str = option("", "required: the offline checkpoint (last-train): its p starts the policy, its pi "
                                 "acts")
    method: str = option("hierarchical", "hierarchical: pi_psi over the checkpoint's skills; bc: a BC checkpoint's "
                                         "policy fine-tuned over actions, kept near itself; flat: SAC over actions "
                                         "from scratch (the checkpoint gives only its shape and goal table)",
                         choices=("hierarchical", "bc", "flat"))
    level: str = option("BabyAI-BossLevel-v0", "the downstream task")
    out: str = option("runs/rl", "output folder: rl_state.pt, checkpoint.pt, curve.csv, curve.png")
    steps: int = option(20_000, "budget in environment steps; a finished or interrupted run resumes to a larger one "
                                "if its budget was a multiple of --eval-every")
    envs: int = option(16, "episodes collected at once (vectorised in-process environments), then the updates they "
                           "owe: 16 collect about 1.3 times as many steps per second as 8 (docs/BENCHMARKS.md)")
    max_steps: int = option(256, "step limit of every episode, training and held-out (the level's own if smaller)")
    tune: str = option("auto", "what learns: heads (pi_psi's heads on the checkpoint's frozen trunk, critics as "
                               "heads on it; updates on single transitions) or all (every weight, on whole "
                               "episodes); auto: heads, but all for --method flat, which has no trunk to keep",
                       choices=("auto", "heads", "all"))
    batch: int = option(256, "replayed transitions per gradient step (--tune heads)")
    batch_episodes: int = option(8, "replayed whole episodes (or spans, --update-span) per gradient step (--tune all)")
    update_span: int = option(0, "--tune all: replay a span of this many steps of each episode, with the history "
                                 "before it that the attention window lets reach it, instead of the whole "
                                 "episode: the same values there, at a cost bounded by --window; 0: whole episodes")
    window: int = option(0, "causal attention span in steps of the networks that act and learn (0: the "
                            "checkpoint's); it stays in the policy's checkpoint")
    updates_per_step: float = option(0.25, "gradient steps per collected environment step")
    replay: int = option(100_000, "replay capacity in steps")
    eval_every: int = option(5_000, "environment steps between evaluations")
    eval_episodes: int = option(32, "held-out evaluation episodes")
    save_every: int = option(0, "environment steps between saves of rl_state.pt besides the one at each evaluation "
                                "(at the end of the round that passes each multiple), so that a killed run loses at "
                                "most about this many; it does not change the run, and may differ on resume. "
                                "0: at evaluations only")
    alpha_1: float = option(0.01, "weight of KL(pi_psi(k) || p(k)) (paper: 0.01)")
    alpha_2: float = option(1.0, "weight of KL(pi_psi(beta) || p(beta)) (paper: 1)")
    gamma: float = option(0.99, "discount (paper: 0.99)")
    temperature: float = option(1.0, "SAC temperature, on both KL terms (paper: 1); where it starts with --target-kl")
    target_kl: float = option(0.0, "learn the temperature (SAC's automatic entropy tuning, the KL from the prior in "
                                   "place of the entropy) so that the KL terms' mean cost per step, alpha_2 KL_beta + "
                                   "pi_psi(beta=1) alpha_1 KL_k, stays here; 0: the temperature stays fixed. For "
                                   "flat SAC from scratch (a uniform prior) with --alpha-1 1, log 7 - H: the target "
                                   "entropy H in nats")
    n_step: int = option(1, "rewards summed over this many steps before the critics bootstrap (n-step return, "
                            "uncorrected: the steps between follow the replayed choices, and their KL terms are "
                            "left out of the sum)")
    actor_after: int = option(0, "environment steps before pi_psi and the temperature learn; until then only the "
                                 "critics do, so the actor starts from critics of the prior's own returns instead "
                                 "of untrained ones (critic warm-up, as fine-tuning a pretrained policy does)")
    polyak: float = option(0.005, "how fast the target critics follow the critics, per update")
    lr: float = option(3e-4, "Adam learning rate of the actor (pi_psi)")
    critic_lr: float = option(3e-4, "Adam learning rate of the critics")
    temperature_lr: float = option(3e-4, "Adam learning rate of log T with --target-kl: each update moves log T "
                                         "by about this much, so at 3e-4 T takes some 2,300 updates to halve")
    seed: int = option(0, "random seed (updates, sampled choices)")
    device: str = option("cpu", "cpu, cuda, ...")
    graph: bool = option(False, "collect through node teams (env_bridge, skill_node, policy_node, recorder) on the "
                                "ROS graph instead of in-process; the skill nodes follow the policy as it learns")
    workers: int = option(2, "--graph: node teams side by side")
    pace: bool = option(True, "--graph: each round lets the teams begin just the episodes it learns from, so none "
                              "is played only to be passed over and the teams idle while the learner updates "
                              "(--no-pace: they play on, and the older episodes are passed over)")

    def check(self) -> None:
        """ValueError (UnknownLevelError, a ValueError, for the level) naming the first setting that cannot work
        (as its command-line flag), before the checkpoint is read."""
        from ..envs.babyai import check_level
        from ..models.checkpoint import device_problem

        check_level(self.level)
        if not self.checkpoint:
            raise ValueError("--checkpoint: required (a checkpoint.pt written by last-train)")
        flag = lambda name: flag_of(RLConfig.__dataclass_fields__[name])  # noqa: E731
        for name in ("steps", "envs", "batch", "batch_episodes", "n_step", "replay", "eval_every", "eval_episodes",
                     "max_steps", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{flag(name)} {getattr(self, name)}: must be >= 1")
        for name in ("window", "update_span", "save_every"):  # 0: off
            if getattr(self, name) < 0:
                raise ValueError(f"{flag(name)} {getattr(self, name)}: must be >= 0 (0: off)")
        resolved_tune(self)
        bounds = {"updates_per_step": (0, False), "alpha_1": (0, True), "alpha_2": (0, True), "target_kl": (0, True),
                  "temperature": (0, False), "lr": (0, False), "critic_lr": (0, False), "temperature_lr": (0, False),
                  "gamma": (0, False), "polyak": (0, False)}  # name: (lower bound, whether it may equal it)
        for name, (low, equal) in bounds.items():
            v = getattr(self, name)
            if not math.isfinite(v) or v < low or (v == low and not equal):
                raise ValueError(f"{flag(name)} {v}: must be a finite number {'>=' if equal else '>'} {low}")
        for name in ("gamma", "polyak"):
            if getattr(self, name) > 1:
                raise ValueError(f"{flag(name)} {getattr(self, name)}: must be at most 1")
        if device_problem(self.device):
            raise ValueError(f"--device {self.device}: {device_problem(self.device)}")


def resolved_tune(cfg: RLConfig) -> str:
    """What learns ("heads" or "all"), --tune auto resolved; ValueError for settings that contradict it."""
    tune = ("all" if cfg.method == "flat" else "heads") if cfg.tune == "auto" else cfg.tune
    if cfg.method == "flat" and tune != "all":
        raise ValueError("--method flat learns from scratch: its trunk must learn too (--tune all)")
    if cfg.update_span and tune != "all":
        raise ValueError(f"--update-span {cfg.update_span}: spans of episodes are for --tune all; --tune heads "
                         "replays single transitions")
    return tune


@dataclass
class ReportConfig:
    runs: list[str] = option([], "a method and its runs (globs allowed)", positional=True, required=True,
                             metavar="NAME=FOLDER[,FOLDER...]")
    out: str = option("", "folder for report.md and curves.png (none: the tables are printed only)")
    target: float = option(0.0, "held-out success (%) whose first crossing each seed's steps are counted to; "
                                "0: the best start among the methods plus 5 points")
    budget: int = option(0, "environment steps the comparison ends at (0: the shortest run's last evaluation)")
    title: str = option("", "the picture's title (none: the runs' level)")
    draws: int = option(2000, "bootstrap draws of the paired change")

    def check(self) -> None:
        """ValueError naming the first setting that cannot work, before any run is read."""
        if not self.runs:
            raise ValueError("give at least one NAME=FOLDER[,FOLDER...]")
        if self.target < 0 or self.target > 100 or self.budget < 0 or self.draws < 1:
            raise ValueError("--target is a success in % (0-100), --budget steps >= 0, --draws >= 1")
