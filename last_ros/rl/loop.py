"""last-rl's loop (ROS-free): collect, replay, update, evaluate, checkpoint; resumable to the same result.

    1. collect  `envs` episodes at once with the current pi_psi (sampled) and the frozen pi, through
                the test-time hierarchy (agent.Agent), on training seeds of the task (envs/levels.py);
                collection stops on the step of the next evaluation or the end of the budget, and the
                episodes still running end there as at a time limit, so both fall on their exact step
    2. replay   keep them: as transitions with the frozen trunk's state (--tune heads, rl/sac.py
                Transitions), or whole (--tune all, Replay)
    3. update   `updates_per_step` gradient steps per collected step, each on `batch` replayed
                transitions (heads) or episodes (all)
    4. evaluate every `eval_every` steps: greedy, on the task's held-out evaluation seeds
    5. save     the learner, the replay, the random state and the curve (rl_state.pt), and pi_psi as a
                checkpoint that skill_node runs unchanged (checkpoint.pt: the offline checkpoint with
                p replaced), at each evaluation and, with `save_every`, between them

What it shows: curve.csv/png (held-out success, return and length at each evaluation), train.csv (per
round of collected episodes: their success, return and length under the sampled policy, and the mean
loss terms of its updates), the same in TensorBoard (--out/tensorboard, against environment steps), and
progress lines (a bar on a terminal) while it evaluates.

Iterations are whole (every episode collected ends before the updates), so a checkpoint holds no
episode in the middle and a killed run resumes to exactly what it would have done.
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ..agent import Agent, Checkpoint
from ..data import BagTail
from ..envs.levels import eval_seeds, rl_seeds
from ..evaluate.graph import failed_member, start_team
from ..evaluate.rollout import run_episodes
from ..models.checkpoint import CheckpointError, load_checkpoint, read_torch, save_checkpoint
from ..options import differences
from ..outputs import hold
from ..plots import plot_rl_curves
from ..progress import Progress
from ..runs import Stopped, restore_threads, tensorboard, write_csv
from .config import RLConfig, resolved_tune
from .replay import episode_record
from .sac import ActionChoice, HighLevelSAC, UniformChoice


class RLStopped(Stopped):
    """A run that could not start or go on (a bad checkpoint, settings its --out was not made with, a full
    disk): status 2, the state saved before kept."""


@dataclass
class RLResult:
    level: str
    curve: list[dict]  # one row per held-out evaluation: steps, updates, success, return, length
    train: list[dict]  # one row per round of collected episodes
    checkpoint: str  # pi_psi, a checkpoint skill_node runs as it is

    def lines(self) -> str:
        """The closing line last-rl prints."""
        first, last = self.curve[0], self.curve[-1]
        return (f"\n{self.level}: held-out success {first['success']:.1%} at 0 steps, {last['success']:.1%} after "
                f"{last['steps']} steps ({last['updates']} updates); policy {self.checkpoint}")


def run(cfg: RLConfig, progress: bool = True) -> RLResult:
    """last-rl after parsing: train_rl on the task, its failures as RLStopped in one line; KeyboardInterrupt
    comes through with the last saved state kept (interrupted() says when it was written)."""
    try:
        cfg.check()
        result = train_rl(cfg, progress=progress)
    except (CheckpointError, ValueError, OSError) as exc:  # OSError: a full disk
        raise RLStopped(str(exc), 2) from None
    return RLResult(cfg.level, result["curve"], result["train"], result["checkpoint"])


def interrupted(cfg: RLConfig) -> str:
    """What an interrupted run kept: rl_state.pt as last written, or nothing yet."""
    state = Path(cfg.out) / "rl_state.pt"
    when = "at each evaluation" + (f" and every {cfg.save_every} steps" if cfg.save_every else "")
    return (f"{state}, written at {time.strftime('%H:%M:%S', time.localtime(state.stat().st_mtime))} (it is saved "
            f"{when}), is kept" if state.exists() else f"nothing was saved yet (the state is written {when})")


def train_rl(cfg: RLConfig, log=print, make_env=None, progress: bool = True) -> dict:
    """Run (or resume) online RL; returns {"curve": [...], "train": [...], "checkpoint": path, "timeline": this
    sitting's [(perf_counter seconds, "eval" or "update", environment steps so far)], what the benchmark
    times}."""
    tune = resolved_tune(cfg)  # before --out is made: contradictory settings leave nothing behind
    level_env = (lambda level: make_env()) if make_env is not None else None  # run_episodes' make_env(level)
    out = Path(cfg.out)
    ckpt = Checkpoint(cfg.checkpoint, cfg.device, window=cfg.window or None)  # a bad one: --out is not made
    held = hold(out, "last-rl")  # noqa: F841 (held while this runs: a second last-rl on it is refused)
    torch.manual_seed(cfg.seed)
    if cfg.graph and cfg.method != "hierarchical":
        raise ValueError("--graph runs skill nodes: it needs --method hierarchical")
    start, kept, prior = _policy_and_prior(cfg, ckpt)
    sac = HighLevelSAC(start, kept, cfg, prior=prior, tune=tune)
    batch_size = cfg.batch if tune == "heads" else cfg.batch_episodes
    flat = cfg.method != "hierarchical"
    replay, done_steps, episodes, curve, rounds, owed = sac.new_replay(cfg.replay), 0, 0, [], [], 0.0
    state_path = out / "rl_state.pt"
    source = hashlib.sha256(Path(ckpt.path).read_bytes()).hexdigest()  # what the run starts from, by content
    if state_path.exists():
        # on the CPU: the RNG states must be CPU tensors, the replay stays on the CPU as new episodes do,
        # and load_state_dict puts the weights on the learner's device
        try:  # cut short by a full disk, or not ours: never a traceback
            state = read_torch(state_path, "cpu", "RL state")
        except CheckpointError as exc:
            raise ValueError(f"{exc}; move it away to start over, or use another --out") from None
        missing = [k for k in STATE_FIELDS if not isinstance(state, dict) or k not in state]
        if missing:  # another program's file, or a last-train checkpoint put there
            raise ValueError(f"{state_path}: not a last-rl state (no {', '.join(missing)}); move it away to start "
                             "over, or use another --out")
        # a setting the state predates was at its default there
        there, now = {**asdict(RLConfig()), **state["config"]}, asdict(cfg)
        there["save_every"] = now["save_every"]  # when it saves is not what it learns
        # The budget may grow: a run whose budget fell on its evaluation grid was, up to there, exactly what
        # the longer run does (collection stops at every grid step either way).
        if there["steps"] != now["steps"] and there["steps"] % cfg.eval_every == 0 and now["steps"] >= state["steps"]:
            log(f"extending the budget of {state_path} from {there['steps']} to {now['steps']} steps")
            there["steps"] = now["steps"]
        if there != now:
            differ = differences(there, now)
            raise ValueError(f"{state_path}: made with other settings ({'; '.join(differ)}); use another --out")
        if state.get("source", source) != source:  # the same path, another file: the run learned from that one
            raise ValueError(f"{state_path}: made from another {ckpt.path} (its content changed since the run "
                             "began); use another --out")
        sac.load(state["learner"])
        replay = sac.restore_replay(state["replay"], state_path)
        done_steps, episodes, curve = state["steps"], state["episodes"], state["curve"]
        rounds = state.get("train", [])  # rounds collected after its last save are collected again
        owed = state.get("owed", 0.0)  # the fraction of an update the steps so far owe
        torch.set_rng_state(state["rng"])
        restore_threads(state.get("threads"), log)
        log(f"resuming {state_path} at {done_steps} steps")
    choices = f"{sac.actor.cfg.K} actions" if flat else f"{len(kept) if kept else sac.actor.cfg.K} skills"
    log(f"{cfg.level}: {ckpt.name} from {cfg.checkpoint}, {cfg.method} SAC over {choices} ({tune} learn), "
        f"budget {cfg.steps} steps, {cfg.envs} episodes at once, {cfg.updates_per_step} updates per step on "
        f"{batch_size} {'transitions' if tune == 'heads' else 'episodes'}")
    next_eval = (done_steps // cfg.eval_every + 1) * cfg.eval_every if curve else 0
    t0, collector, timeline = time.perf_counter(), None, []
    saved_at = done_steps if curve else None  # the steps of the policy on disk
    # a resumed sitting logs past its state's step: what a killed one logged there is dropped
    writer = tensorboard(out, purge_step=done_steps + 1 if curve else None)
    try:
        while True:
            final = done_steps >= cfg.steps
            if done_steps >= next_eval or (final and curve[-1]["steps"] != done_steps):
                # 4. evaluate (at 0 too: the offline policy's success; and at the end of the budget)
                # greedy, as the nodes run it; and sampled, as SAC's policy acts in training (its draws
                # seeded per episode: the same episodes every time, the training's random state untouched)
                bar = Progress(2 * cfg.eval_episodes, f"evaluating at {done_steps} steps", "ep", progress)
                res, sampled = (run_episodes(Agent(ckpt, min(cfg.eval_episodes, 32), greedy, sac.actor, primitive=flat),
                                             [(cfg.level, s) for s in eval_seeds(cfg.level, cfg.eval_episodes)],
                                             "rl", max_steps=cfg.max_steps, make_env=level_env,
                                             on_episode=lambda r: bar.update(1))
                                for greedy in (True, False))
                bar.close()
                # per held-out seed too ("won", in seed order): two points of a curve pair up episode by episode
                curve.append({"steps": done_steps, "success": sum(r.success for r in res) / len(res),
                              "return": sum(r.reward for r in res) / len(res),
                              "length": sum(r.steps for r in res) / len(res),
                              "episodes": episodes, "updates": sac.updates,
                              "won": "".join("1" if r.success else "0" for r in res),
                              "success_sampled": sum(r.success for r in sampled) / len(sampled),
                              "won_sampled": "".join("1" if r.success else "0" for r in sampled)})
                timeline.append((time.perf_counter(), "eval", done_steps))
                log(f"steps {done_steps}: success {curve[-1]['success']:.1%} over {len(res)} held-out episodes "
                    f"(sampled: {curve[-1]['success_sampled']:.1%}), {sac.updates} updates, "
                    f"{time.perf_counter() - t0:.0f} s")
                _scalars(writer, "eval", curve[-1], ("success", "return", "length", "success_sampled"), done_steps)
                next_eval = (done_steps // cfg.eval_every + 1) * cfg.eval_every
                _save(out, cfg, sac, replay, steps=done_steps, episodes=episodes, curve=curve, rounds=rounds,
                      owed=owed, source=source, ckpt=ckpt)
                saved_at = done_steps
                _write_curve(out, curve, cfg.level)
            if final:
                break
            # 1. collect, 2. replay
            if cfg.graph:
                collector = collector or GraphCollector(cfg, out, episodes, paced=cfg.pace)
                records = collector.collect(cfg.envs, ckpt.goals)
                used = len(records)
            else:
                agent = Agent(ckpt, cfg.envs, False, sac.actor, primitive=flat)
                seeds = rl_seeds(cfg.level, episodes, cfg.envs)
                # collection stops on the step of the next evaluation or the end of the budget, cutting the
                # episodes still running there as a time limit would
                res = run_episodes(agent, [(cfg.level, s) for s in seeds], "rl", max_steps=cfg.max_steps, trace=True,
                                   make_env=level_env, budget=min(next_eval, cfg.steps) - done_steps)
                records = [episode_record(r, ckpt.goals(r.mission)) for r in res]
                used = max(seeds.index(r.seed) for r in res) + 1  # the seeds up to the last that played
            sac.remember(replay, records)
            before = done_steps
            for record in records:
                done_steps += len(record["actions"])
                owed += len(record["actions"]) * cfg.updates_per_step
            episodes += used
            # 3. update (the round's terms: their mean over its updates)
            sums, n = {}, 0
            while owed >= 1:
                for k, v in sac.update(sac.sample(replay, batch_size, cfg.device),
                                       actor=done_steps > cfg.actor_after).items():
                    sums[k] = sums.get(k, 0.0) + v
                n, owed = n + 1, owed - 1
            terms = {k: v / n for k, v in sums.items()}
            bad = ([f"{k} = {v}" for k, v in terms.items() if not math.isfinite(v)] + sac.nonfinite()) if n else []
            if bad:  # never saved: the policy and the state on disk are the last finite ones
                raise ValueError(f"steps {done_steps}: {', '.join(bad)} not finite after update {sac.updates} "
                                 f"(lower --lr or --critic-lr); RL stopped, the policy saved at steps "
                                 f"{saved_at} kept in {out / 'checkpoint.pt'}")
            # what the sampled policy did on this round's training episodes. A round that the budget or the
            # evaluation grid cut short leaves them blank: the episodes that ended there are the short, won
            # ones, and counting the cut ones as failures would mislead the other way
            whole = not any(r.get("cut") for r in records)
            row = {"steps": done_steps, "episodes": len(records), "updates": sac.updates, **terms}
            if whole:
                row |= {"success": sum(r["terminated"] and float(r["rewards"].sum()) > 0 for r in records) / len(records),
                        "return": sum(float(r["rewards"].sum()) for r in records) / len(records),
                        "length": sum(len(r["actions"]) for r in records) / len(records)}
                _scalars(writer, "train", row, ("success", "return", "length"), done_steps)
            rounds.append(row)
            write_csv(out / "train.csv", rounds, TRAIN_FIELDS)  # whole: a killed sitting's rows past its save go
            _scalars(writer, "loss", terms, terms, done_steps)
            # 5. save between evaluations (one that falls due on an evaluation's step is that evaluation's)
            due = bool(cfg.save_every) and done_steps // cfg.save_every > before // cfg.save_every \
                and done_steps < min(next_eval, cfg.steps)
            if due:  # the policy too, which --graph's skill nodes follow
                _save(out, cfg, sac, replay, steps=done_steps, episodes=episodes, curve=curve, rounds=rounds,
                      owed=owed, source=source, ckpt=ckpt)
                saved_at = done_steps
            if terms:
                timeline.append((time.perf_counter(), "update", done_steps))
                said = f"train success {row['success']:.0%} over {len(records)}" if whole else "a round cut short"
                log(f"steps {done_steps}: {said}  "
                    + "  ".join(f"{k} {v:.4f}" for k, v in terms.items()))
                if cfg.graph and not due:  # the skill nodes take it up at their next episode
                    _save_policy(out, cfg, sac, done_steps, curve, ckpt)
                    saved_at = done_steps
    finally:
        if writer is not None:
            writer.close()
        if collector is not None:
            collector.close()
            log(f"graph: {episodes} episodes learned from, {collector.passed_over} older ones passed over")
    return {"curve": curve, "train": rounds, "checkpoint": str(out / "checkpoint.pt"), "timeline": timeline}


def _policy_and_prior(cfg: RLConfig, ckpt) -> tuple:
    """(the policy pi_psi starts from, the skills it chooses among, the prior it is kept near)."""
    if cfg.method == "hierarchical":
        if not ckpt.method.skills:
            raise ValueError(f"{cfg.checkpoint}: a {ckpt.name} checkpoint has no skills to choose among; "
                             "--method bc fine-tunes its policy")
        return ckpt.models["p"], ckpt.kept, None
    pi = ckpt.models["pi"]
    if pi.use_skills:
        raise ValueError(f"{cfg.checkpoint}: --method {cfg.method} needs a checkpoint without skills (BC)")
    if cfg.method == "bc":
        return ActionChoice(pi), None, None
    fresh = copy.deepcopy(pi)
    for m in fresh.modules():  # from scratch: new weights, the checkpoint's shape
        if hasattr(m, "reset_parameters") and m is not fresh:
            m.reset_parameters()
    return ActionChoice(fresh), None, UniformChoice(fresh)


class GraphCollector:
    """Experience from node teams on the ROS graph: per worker an env_bridge (driver:=policy, playing
    training seeds of the task), a skill_node that samples and reads the policy file again whenever the
    learner rewrites it, a policy_node and a recorder. The learner takes the completed episodes from the
    recorders' bags. Which weights played which episode depends on timing, so a run over the graph resumes,
    but not to the identical result.

    The teams are paced by the learner (`paced`, the default): each bridge begins only the episodes its
    credit file grants (env_bridge's credit_file), and a round grants just the episodes it asks for, so the
    teams play while the learner waits for them and are idle while it updates: no episode is played only to be
    passed over, and the teams take no CPU from the updates. Unpaced, they play on while the learner
    updates, and the older episodes are passed over (`passed_over`)."""

    def __init__(self, cfg: RLConfig, out: Path, episodes_done: int, paced: bool = True):
        run = uuid.uuid4().hex[:8]
        self.bags = out / "bags" / run
        (out / "logs").mkdir(parents=True, exist_ok=True)
        self.credits = [out / "credits" / run / f"w{w}" for w in range(cfg.workers)] if paced else []
        self.granted = [0] * cfg.workers
        for w in range(len(self.credits)):
            self._write_credit(w)
        self.teams = [start_team(f"/rl{run}/w{w}", out / "checkpoint.pt", True, [cfg.level],
                                 [rl_seeds(cfg.level, episodes_done + w, 1).start], 0, self.bags / f"w{w}",
                                 seed_stride=cfg.workers, max_steps=cfg.max_steps, greedy=False, reload=True,
                                 logs=out / "logs", action_timeout_s=60.0, device=cfg.device,
                                 credit_file=self.credits[w] if paced else None)
                      for w in range(cfg.workers)]
        self.tails: dict = {}  # bag file -> BagTail: each look reads only what was appended
        self.pending: list = []  # complete episodes not yet handed to the learner
        self.arrived = 0  # episodes recorded so far, those left out as unusable included
        self.passed_over = 0
        self.next_team = 0  # where the next credit goes

    def _grant(self, more: int) -> None:
        """`more` episodes more, dealt to the teams in turn from where the last grant stopped."""
        touched = set()
        for _ in range(more):
            self.granted[self.next_team] += 1
            touched.add(self.next_team)
            self.next_team = (self.next_team + 1) % len(self.credits)
        for w in touched:
            self._write_credit(w)

    def _write_credit(self, w: int) -> None:
        """Team w's credit file, written whole (a bridge never reads a count in part)."""
        path = self.credits[w]
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(f"{self.granted[w]}\n")
        os.replace(tmp, path)

    def collect(self, n: int, goals) -> list[dict]:
        """The `n` newest episodes completed since the last call, as replay records. Paced, the round grants
        `n` episodes over the teams (and one more for each that arrives unusable); unpaced, the teams play
        on while the learner updates, faster than it learns at its updates per step, and older episodes,
        played by older policies, are passed over, so that the budget and the update ratio count what the
        learner used."""
        if self.credits:
            self._grant(n)
        while True:
            for team in self.teams:
                proc = failed_member(team, skip=())  # its bridge plays for ever: it too must not end
                if proc is not None:
                    raise RuntimeError(f"{proc.name} exited with status {proc.proc.returncode}: "
                                       + " | ".join(proc.lines[-3:]))
            for path in sorted(self.bags.rglob("*.mcap")) if self.bags.exists() else []:
                tail = self.tails.setdefault(path, BagTail(path))
                new = tail.new_episodes(skills=True)
                self.arrived += len(new)
                self.pending += [t for t in new if t.skills is not None and (t.skills >= 0).all()]
            if len(self.pending) >= n:
                new, self.pending = self.pending, []
                self.passed_over += len(new) - n
                newest = sorted(new, key=lambda t: t.provenance.episode_id)[-n:]  # the teams keep pace
                return [_record(t, goals(t.goal)) for t in newest]
            if self.credits and self.arrived >= sum(self.granted):  # all granted came, some unusable: more
                self._grant(n - len(self.pending))
            time.sleep(0.02 if self.credits else 0.2)

    def close(self) -> None:
        for team in self.teams:
            for proc in team.values():
                proc.stop()


def _record(traj, goal: torch.Tensor) -> dict:
    """A recorded episode (a bag's Trajectory) as the replay stores it, its final observation included."""
    import numpy as np

    return {"images": torch.as_tensor(np.concatenate([traj.images, traj.final_image[None]]), dtype=torch.uint8),
            "directions": torch.as_tensor(np.append(traj.directions, traj.final_direction).astype(np.int64)),
            "actions": torch.as_tensor(traj.actions), "skills": torch.as_tensor(traj.skills),
            "rewards": torch.as_tensor(traj.rewards), "terminated": bool(traj.terminated), "goal": goal.cpu()}


STATE_FIELDS = ("config", "learner", "replay", "steps", "episodes", "curve", "rng")  # what a resume reads


def _save(out, cfg, sac, replay, *, steps, episodes, curve, rounds, owed, source, ckpt) -> None:
    state = {"config": asdict(cfg), "learner": sac.state(), "replay": replay.state(), "steps": steps,
             "episodes": episodes, "curve": curve, "train": rounds, "owed": owed, "source": source,
             "rng": torch.get_rng_state(), "threads": torch.get_num_threads()}
    save_checkpoint(out / "rl_state.pt", state)
    _save_policy(out, cfg, sac, steps, curve, ckpt)


def _save_policy(out, cfg, sac, steps, curve, ckpt) -> None:
    """The policy as a checkpoint skill_node (or, flat, policy_node) loads and runs unchanged."""
    policy = load_checkpoint(ckpt.path)
    if cfg.method == "hierarchical":  # pi_psi where p was
        replaced = {f"p.{k}": v for k, v in sac.actor.state_dict().items()}
    else:  # the flat policy where BC's pi was
        replaced = {f"pi.{k}": v for k, v in sac.actor.policy.state_dict().items()}
    policy["models"] = {**policy["models"], **replaced}
    if cfg.window:  # the span it learned to act with
        policy["model_config"] = {**policy["model_config"], "window": cfg.window}
    policy["rl"] = {"from": str(ckpt.path), "level": cfg.level, "steps": steps, "updates": sac.updates,
                    "success": curve[-1]["success"] if curve else None}
    save_checkpoint(out / "checkpoint.pt", policy)


def _write_curve(out: Path, curve: list[dict], level: str) -> None:
    """curve.csv and curve.png: held-out success (greedy and sampled) against environment steps."""
    if not curve:
        return
    # an older state's rows have fewer fields; the level on every row, so that the file alone says what it
    # measured (last-rl-report reads it, here or copied elsewhere)
    write_csv(out / "curve.csv", [{"level": level, **c} for c in curve])
    sampled = [{"steps": c["steps"], "success": c["success_sampled"]} for c in curve if "success_sampled" in c]
    plot_rl_curves({"pi_psi, greedy": curve, **({"pi_psi, sampled": sampled} if sampled else {})}, out / "curve.png",
                   f"{level}: held-out success during online RL")


TRAIN_FIELDS = ("steps", "episodes", "updates", "success", "return", "length", "q_loss", "pi_loss", "kl_beta",
                "kl_cost", "temperature", "q_mean")


def _scalars(writer, group: str, row: dict, names, step: int) -> None:
    if writer is not None:
        for name in names:
            writer.add_scalar(f"{group}/{name}", row[name], step)
