"""Step 4: online RL with the high-level SAC. A two-skill bandit where one skill pays is learned; with no
reward the policy stays at the prior; a killed last-rl resumes to the same result, and skill_node runs its
policy on the live graph unchanged (the SAC's maths on hand-made episodes: test_sac.py)."""

import csv
import re
import shutil
import signal
import subprocess
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import EVAL_LEVEL, SMALL_MODEL, cli, play_team, wait_for
from last_ros.envs.babyai import Step

MISSION = "pull the arm that pays"


class Bandit:
    """One step: action 1 pays `pay`, any other action 0 (an environment with the Episode interface)."""

    def __init__(self, pay: float = 1.0):
        self.pay, self.last, self.seed = pay, None, None

    def reset(self, seed):
        self.seed = seed
        self.last = Step(0, np.zeros((7, 7, 3), np.uint8), 0, MISSION)
        return self.last

    def step(self, action):
        self.last = Step(1, np.zeros((7, 7, 3), np.uint8), 0, MISSION, self.pay * (action == 1), True)
        return self.last

    def close(self):
        pass


@pytest.fixture(scope="module")
def bandit_checkpoint(tmp_path_factory):
    return _bandit("last", tmp_path_factory.mktemp("bandit"))


def _bandit(method: str, folder: Path) -> Path:
    """A `method` checkpoint with two skills; a frozen pi trained so that skill k takes action k, and a p
    that prefers neither."""
    from last_ros.models import methods
    from last_ros.models.checkpoint import build_models
    from last_ros.models.transformers import ModelConfig

    torch.manual_seed(0)
    mcfg = ModelConfig(**SMALL_MODEL, K=2, window=8)
    models = build_models(methods.get(method), mcfg)
    G = F.normalize(torch.randn(1, mcfg.lang_dim), dim=-1)
    batch = {"images": torch.zeros(2, 1, 7, 7, 3, dtype=torch.long), "directions": torch.zeros(2, 1, dtype=torch.long),
             "actions": torch.zeros(2, 1, dtype=torch.long), "G": G.expand(2, -1), "mask": torch.ones(2, 1, dtype=torch.bool)}
    k = F.one_hot(torch.tensor([[0], [1]]), 2).float()
    opt = torch.optim.Adam(models["pi"].parameters(), lr=1e-2)
    for _ in range(200):
        loss = F.cross_entropy(models["pi"](batch, k)[:, 0], torch.tensor([0, 1]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():  # p: no preference between the two skills
        models["p"].k_head[-1].weight.zero_()
        models["p"].k_head[-1].bias.zero_()
    return _save(folder / "checkpoint.pt", method, mcfg, models, G, kept={0: 1, 1: 1})


def _save(path: Path, method: str, mcfg, models, G, kept) -> Path:
    """The checkpoint of hand-made networks, as last-train writes one (models.checkpoint), after an epoch."""
    from last_ros.models import methods
    from last_ros.models.checkpoint import checkpoint, save_checkpoint
    from last_ros.tvi.config import TrainConfig

    save_checkpoint(path, checkpoint(methods.get(method), mcfg, models, [MISSION], G,
                                     config=asdict(TrainConfig(method=method, K=2)), kept=kept, epoch=1))
    return path


def _train(ckpt, tmp_path, pay, steps=480, **options):
    from last_ros.rl.loop import RLConfig, train_rl

    cfg = RLConfig(**{**dict(checkpoint=str(ckpt), level=EVAL_LEVEL, out=str(tmp_path / "rl"), steps=steps, envs=8,
                             batch=16, updates_per_step=0.25, eval_every=steps, eval_episodes=8, lr=1e-3,
                             critic_lr=1e-3), **options})
    return train_rl(cfg, log=lambda *_: None, make_env=lambda: Bandit(pay)), cfg


def _choice(path):
    """pi_psi(k | the bandit's first step) of a checkpoint."""
    from last_ros.agent import Checkpoint

    ckpt = Checkpoint(path)
    high = ckpt.high_level()
    high.reset(0, ckpt.goals(MISSION))
    return high.step(np.zeros((1, 7, 7, 3), np.uint8), [0], [-1]).k_probs[0]


@pytest.mark.slow
def test_the_skill_that_pays_is_learned(bandit_checkpoint, tmp_path):
    before = _choice(bandit_checkpoint)
    assert abs(before[1] - 0.5) < 0.05  # p prefers neither
    result, _ = _train(bandit_checkpoint, tmp_path, pay=1.0)
    after = _choice(result["checkpoint"])
    assert after[1] > 0.95, after
    assert result["curve"][0]["success"] < 1 and result["curve"][-1]["success"] == 1.0


@pytest.mark.slow
def test_the_report_puts_runs_side_by_side_paired_on_their_episodes(bandit_checkpoint, tmp_path):
    """last-rl-report: each seed's curve, the bands over seeds, the change paired on the same held-out episodes
    and the steps to a target, from the runs' curve.csv (or a copy of it alone); what it cannot compare is
    refused by name."""
    runs = {}
    for name, pay, seed in (("pays", 1.0, 0), ("pays", 1.0, 1), ("unpaid", 0.0, 0)):
        result, cfg = _train(bandit_checkpoint, tmp_path / f"{name}{seed}", pay=pay, steps=160, eval_every=80,
                             seed=seed)
        runs.setdefault(name, []).append((cfg.out, f"{name}{seed}/rl", result["curve"]))
    # a copy of one curve.csv alone stands for its run; one without its level column (as written before it
    # had one) takes the level from the rl_state.pt beside it
    (tmp_path / "copy").mkdir()
    shutil.copy(Path(runs["pays"][1][0]) / "curve.csv", tmp_path / "copy" / "curve.csv")
    runs["pays"][1] = (str(tmp_path / "copy"), "copy", runs["pays"][1][2])
    older = Path(runs["unpaid"][0][0]) / "curve.csv"
    rows = list(csv.DictReader(open(older)))
    assert {r["level"] for r in rows} == {EVAL_LEVEL}
    with open(older, "w", newline="") as f:
        w = csv.DictWriter(f, [k for k in rows[0] if k != "level"], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    argv = [f"{m}={','.join(out for out, _, _ in rs)}" for m, rs in runs.items()]
    r = cli("last-rl-report", *argv, "--target", "100", "--out", tmp_path / "report")
    assert r.returncode == 0, r.stderr
    for m, rs in runs.items():
        for _, run, curve in rs:  # each run named by what tells it from the others
            assert [p["steps"] for p in curve] == [0, 80, 160]
            cells = " | ".join(f"{100 * p['success']:.1f}" for p in curve)
            assert f"| {m} | {run} | {cells} | " in r.stdout, (m, cells, r.stdout)
        curves = [c for _, _, c in rs]
        change = np.mean([np.mean([int(b) - int(a) for a, b in zip(c[0]["won"], c[-1]["won"])]) for c in curves])
        reach = [next((f"{p['steps']:,}" for p in c if p["success"] == 1.0), "not by 160") for c in curves]
        row = next(x for x in r.stdout.splitlines() if x.startswith(f"| {m} | {len(rs)} | "))
        assert f"| {100 * change:+.1f} [" in row and row.endswith(" | " + ", ".join(reach) + " |"), row
    assert "not by 160" in r.stdout and "| pays | 2 |" in r.stdout  # the unpaid run never gets there
    assert (tmp_path / "report" / "report.md").read_text() in r.stdout
    assert (tmp_path / "report" / "curves.png").read_bytes()[:4] == b"\x89PNG"
    for bad, says in [(["x=" + str(tmp_path / "nope")], f"x: {tmp_path / 'nope'}: no such run folder"),
                      (["x=" + str(tmp_path)], f"{tmp_path}: no curve.csv"),
                      ([*argv, "--budget", "320"], "--budget 320: "),
                      ([*argv, "again=" + runs["pays"][0][0]], f"{runs['pays'][0][0]}: given more than once")]:
        r = cli("last-rl-report", *bad)
        assert r.returncode == 2 and says in r.stderr, (bad, r.stderr)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["last-no-mdl", "love", "lisa"])
def test_the_other_skill_methods_fine_tune_the_same_way(tmp_path, method):
    """Step 4's baselines with skills: LAST without MDL, LOVE and LISA checkpoints load into the same SAC."""
    result, _ = _train(_bandit(method, tmp_path), tmp_path, 1.0)
    assert result["curve"][-1]["success"] == 1.0
    assert _choice(result["checkpoint"])[1] > 0.9


@pytest.mark.slow
def test_a_finished_run_extends_its_budget_to_what_a_longer_run_gives(bandit_checkpoint, tmp_path):
    """A budget on the evaluation grid grows on resume, to exactly the longer run; off the grid it cannot
    (the shorter run cut its collection where the longer one does not) and the refusal says so."""
    from last_ros.rl.loop import RLConfig, train_rl

    def run(out, steps, eval_every=40):
        cfg = RLConfig(checkpoint=str(bandit_checkpoint), level=EVAL_LEVEL, out=str(tmp_path / out), steps=steps,
                       envs=8, batch=16, updates_per_step=0.25, eval_every=eval_every, eval_episodes=8)
        return train_rl(cfg, log=lambda *_: None, make_env=lambda: Bandit(1.0), progress=False)

    run("grown", 80)
    grown, longer = run("grown", 120), run("longer", 120)
    assert [c["steps"] for c in grown["curve"]] == [0, 40, 80, 120] and grown["curve"] == longer["curve"]
    a, b = (torch.load(tmp_path / d / "rl_state.pt", weights_only=True) for d in ("grown", "longer"))
    assert all(torch.equal(a["learner"]["actor"][n], b["learner"]["actor"][n]) for n in a["learner"]["actor"])
    assert a["train"] == b["train"]
    run("off", 100, eval_every=40)  # 100: not on the grid of 40
    with pytest.raises(ValueError, match=r"made with other settings \(steps 100 there, 120 now\)"):
        run("off", 120, eval_every=40)


@pytest.mark.slow
def test_a_run_resumes_only_from_the_checkpoint_it_began_with(bandit_checkpoint, tmp_path):
    """The same --checkpoint path holding another file (retrained, copied over) is another run's start: the
    resume is refused, by content, not by name."""
    import shutil

    ckpt = Path(shutil.copy(bandit_checkpoint, tmp_path / "checkpoint.pt"))
    _train(ckpt, tmp_path, pay=1.0, steps=40)
    state = torch.load(ckpt, weights_only=True)
    state["models"]["p.k_head.2.bias"] += 1.0  # another p, under the same path (saved as a training would)
    from last_ros.models.checkpoint import save_checkpoint

    save_checkpoint(ckpt, {k: v for k, v in state.items() if k != "digest"})
    with pytest.raises(ValueError, match=r"rl_state.pt: made from another .*checkpoint.pt \(its content changed"):
        _train(ckpt, tmp_path, pay=1.0, steps=40)


@pytest.mark.slow
def test_without_reward_the_policy_stays_at_the_prior(bandit_checkpoint, tmp_path):
    result, _ = _train(bandit_checkpoint, tmp_path, pay=0.0)
    after = _choice(result["checkpoint"])
    assert torch.allclose(after, _choice(bandit_checkpoint), atol=0.02), after


def test_before_actor_after_only_the_critics_learn(bandit_checkpoint, tmp_path):
    """--actor-after: until then the critics learn the prior's returns (half its pulls pay) while pi_psi stays
    p (test_the_skill_that_pays_is_learned: with 0, the actor learns from the start)."""
    result, _ = _train(bandit_checkpoint, tmp_path, pay=1.0, actor_after=480)
    assert torch.allclose(_choice(result["checkpoint"]), _choice(bandit_checkpoint), atol=1e-6)
    assert result["train"][-1]["q_mean"] > 0.1


@pytest.mark.ros
def test_a_killed_run_resumes_to_the_same_result_and_skill_node_runs_its_policy(checkpoints, tmp_path):
    from last_ros.agent import Checkpoint
    from last_ros.envs.levels import eval_seeds
    from last_ros.evaluate import run_in_process

    base = ["last-rl", "--checkpoint", str(checkpoints["last"]), "--level", EVAL_LEVEL, "--steps", "360", "--envs",
            "4", "--eval-every", "120", "--eval-episodes", "4", "--updates-per-step", "0.1", "--batch", "32",
            "--max-steps", "24"]  # rounds of at most 4 x 24 steps: some end whole before the grid cuts one
    whole = cli(*base, "--out", tmp_path / "whole")  # the kill below needs a process; the whole run does not
    assert whole.returncode == 0, whole.stderr[-2000:]
    cut = tmp_path / "cut"
    log = tmp_path / "cut.log"
    # it also saves between evaluations, which changes nothing it learns; it is frozen on the first state
    # saved between two evaluations, so that the resume starts there, mid-way
    proc = subprocess.Popen(base + ["--out", str(cut), "--save-every", "50"], stdout=subprocess.DEVNULL,
                            stderr=log.open("w"))
    saved = lambda: torch.load(cut / "rl_state.pt", weights_only=True)["steps"]  # noqa: E731
    def frozen_past_the_first_evaluation():
        """Read while the run is frozen, so that it cannot run on to its end between the read and the freeze
        (polled, it once did on a quiet machine: the rest of its budget took less than a poll)."""
        assert proc.poll() is None, f"last-rl ended (status {proc.returncode}) before a state past 120 steps was seen"
        proc.send_signal(signal.SIGSTOP)
        if (cut / "rl_state.pt").exists() and saved() > 120:
            return True
        proc.send_signal(signal.SIGCONT)
        return False

    try:  # Ctrl-C: one line that says what is kept, no traceback
        wait_for(frozen_past_the_first_evaluation, 300, "a state saved past the first evaluation", interval=0.01)
        at = saved()  # what the resume starts from: it is written whole, and nothing writes while frozen
        second = cli(*base, "--out", cut)  # a second last-rl on the same --out meanwhile: refused, naming the holder
        assert second.returncode == 2 and f"{cut}: in use by last-rl (pid {proc.pid})" in second.stderr, second.stderr
        proc.send_signal(signal.SIGINT)
        proc.send_signal(signal.SIGCONT)
        proc.wait(60)
    finally:
        proc.kill()
        proc.wait()
    err = log.read_text()
    assert proc.returncode == 130 and "Traceback" not in err, err[-2000:]
    assert re.search(r"last-rl: interrupted; \S+rl_state.pt, written at [\d:]+ \(it is saved at each evaluation "
                     r"and every 50 steps\), is kept; the same command resumes from it", err), err
    again = cli(*base, "--out", cut)  # without --save-every: when it saves is not a setting of the run
    assert again.returncode == 0 and f"resuming {cut / 'rl_state.pt'} at {at} steps" in again.stdout, again.stdout
    assert at % 120, f"frozen on the state of an evaluation ({at} steps), not one between"
    a, b = (torch.load(d / "rl_state.pt", weights_only=True) for d in (tmp_path / "whole", cut))
    assert a["curve"] == b["curve"] and a["steps"] == b["steps"] == 360  # the budget, exactly
    other = cli(*base, "--out", cut, "--gamma", "0.9")  # a resume under other settings names them
    assert other.returncode == 2 and "made with other settings (gamma 0.99 there, 0.9 now)" in other.stderr, other.stderr
    cutshort = tmp_path / "cutshort"
    cutshort.mkdir()
    (cutshort / "rl_state.pt").write_bytes((cut / "rl_state.pt").read_bytes()[:1000])  # a disk that filled up
    r = cli(*base, "--out", cutshort)
    assert r.returncode == 2 and f"{cutshort / 'rl_state.pt'}: not a loadable RL state (damaged, or not a torch file" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert [c["steps"] for c in a["curve"]] == [0, 120, 240, 360]  # evaluated on the grid asked for
    assert all(0 <= c["success_sampled"] <= 1 and len(c["won_sampled"]) == 4 for c in a["curve"])  # and sampled
    assert all(torch.equal(a["learner"]["actor"][n], b["learner"]["actor"][n]) for n in a["learner"]["actor"])
    # what it shows: per-round training figures and TensorBoard, the same after a kill and resume; progress
    # lines, not a carriage-return bar, in a log
    assert (tmp_path / "whole" / "train.csv").read_text() == (cut / "train.csv").read_text()
    rows = (cut / "train.csv").read_text().splitlines()
    assert rows[0].startswith("steps,episodes,updates,success,return,length,q_loss"), rows
    steps = [int(r.split(",")[0]) for r in rows[1:]]
    assert steps == sorted(steps) and steps[-1] == 360 and {120, 240} <= set(steps), rows
    whole_rounds = [r for r in rows[1:] if r.split(",")[3]]  # success filled in: no episode cut by the grid
    assert whole_rounds and len(whole_rounds) < len(rows) - 1, rows
    assert a["train"] == b["train"] and a["train"][-1]["steps"] == 360
    assert "\r" not in whole.stderr and re.search(r"evaluating at 0 steps: 8/8 ep \(100%\)", whole.stderr), whole.stderr
    assert re.search(r"steps \d+: train success \d+% over 4  q_loss", whole.stdout), whole.stdout
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def scalars(run):
        events = EventAccumulator(str(run / "tensorboard"))
        events.Reload()
        assert {"eval/success", "eval/success_sampled", "train/success", "train/return", "train/length", "loss/q_loss",
                "loss/kl_cost"} <= set(
            events.Tags()["scalars"]), events.Tags()
        return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}

    assert scalars(cut) == scalars(tmp_path / "whole")
    assert [s for s, _ in scalars(cut)["eval/success"]] == [0, 120, 240, 360]

    policy = Path(again.stdout.strip().rsplit("policy ", 1)[1])
    seeds = eval_seeds(EVAL_LEVEL, 3)
    want = run_in_process(Checkpoint(policy), EVAL_LEVEL, seeds)
    _, trajs = play_team("/rl", policy, True, EVAL_LEVEL, seeds.start, 3, tmp_path / "bag")
    assert [t.actions.tolist() for t in trajs] == [r.actions for r in want]
    assert [t.skills.tolist() for t in trajs] == [r.skills for r in want]


@pytest.fixture(scope="module")
def bc_bandit_checkpoint(tmp_path_factory):
    """A BC checkpoint (pi over actions, no skills) for the bandit, indifferent between actions 0 and 1."""
    from last_ros.models import methods
    from last_ros.models.checkpoint import build_models
    from last_ros.models.transformers import ModelConfig

    torch.manual_seed(0)
    mcfg = ModelConfig(**SMALL_MODEL, K=2, window=8)
    models = build_models(methods.get("bc"), mcfg)
    with torch.no_grad():
        models["pi"].action_head[-1].weight.zero_()
        models["pi"].action_head[-1].bias.copy_(torch.tensor([2.0, 2.0, -2, -2, -2, -2, -2]))
    G = F.normalize(torch.randn(1, mcfg.lang_dim), dim=-1)
    return _save(tmp_path_factory.mktemp("bc_bandit") / "checkpoint.pt", "bc", mcfg, models, G, kept={})


def _action_probs(path):
    from last_ros.agent import Checkpoint

    ckpt = Checkpoint(path)
    low = ckpt.low_level()
    low.reset(0, ckpt.goals(MISSION))
    return low.step(np.zeros((1, 7, 7, 3), np.uint8), [0])[1][0]


@pytest.mark.slow
@pytest.mark.parametrize("method, more", [("bc", {}), ("flat", {}), ("flat", {"window": 3, "update_span": 2})])
def test_flat_baselines_are_the_same_sac_over_actions(bc_bandit_checkpoint, tmp_path, method, more):
    """BC fine-tuned with SAC (kept near BC) and SAC from scratch learn the paying action; the result is a BC
    checkpoint that policy_node runs, with the attention window it learned with."""
    from last_ros.models.checkpoint import load_checkpoint
    from last_ros.rl.loop import RLConfig, train_rl

    cfg = RLConfig(checkpoint=str(bc_bandit_checkpoint), method=method, level=EVAL_LEVEL, out=str(tmp_path / "rl"),
                   steps=480, envs=8, batch=16, updates_per_step=0.25, eval_every=480, eval_episodes=8, lr=1e-3,
                   critic_lr=1e-3, **more)
    result = train_rl(cfg, log=lambda *_: None, make_env=lambda: Bandit(1.0))
    assert result["curve"][-1]["success"] == 1.0
    assert _action_probs(result["checkpoint"])[1] > 0.9
    assert load_checkpoint(result["checkpoint"])["model_config"]["window"] == more.get("window", 8)


@pytest.mark.ros
def test_collection_over_the_graph_feeds_the_learner_and_the_skill_nodes_follow_it(checkpoints, tmp_path):
    """--graph: node teams play training seeds, the learner takes their episodes from the recorders' bags,
    and each skill node reads the policy again as the learner rewrites it. Paced (the default), the teams
    play just the episodes the learner uses: every recorded episode is learned from, none is passed over,
    and no bridge is left with an episode begun."""
    r = subprocess.run(["last-rl", "--checkpoint", str(checkpoints["last"]), "--level", EVAL_LEVEL, "--graph",
                        "--workers", "2", "--steps", "600", "--envs", "2", "--eval-every", "300", "--eval-episodes",
                        "4", "--updates-per-step", "0.1", "--batch", "4", "--out", str(tmp_path / "g")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    state = torch.load(tmp_path / "g" / "rl_state.pt", weights_only=True)
    # rounds of 2 episodes of at most 256 steps: at least two, so the second plays a policy the first changed
    assert state["steps"] >= 600 and state["learner"]["updates"] > 0 and state["episodes"] >= 4
    skill_logs = [p.read_text() for p in (tmp_path / "g" / "logs").glob("skill_node_*.log")]
    assert len(skill_logs) == 2 and all("reloads of" in log for log in skill_logs)
    assert any(int(log.rsplit("; ", 1)[1].split()[0]) > 0 for log in skill_logs)  # a new policy was taken up
    from last_ros.data import load_trajectories
    played = load_trajectories(tmp_path / "g" / "bags")
    seeds = {t.provenance.seed for t in played}
    from last_ros.envs.levels import rl_seeds
    assert seeds <= set(rl_seeds(EVAL_LEVEL, 0, 1000))  # training seeds, never evaluation ones
    assert len(played) == state["episodes"], (len(played), state["episodes"])  # played = used
    assert f"graph: {state['episodes']} episodes learned from, 0 older ones passed over" in r.stdout, r.stdout[-800:]
    bridge_logs = [p.read_text() for p in (tmp_path / "g" / "logs").glob("env_bridge_*.log")]
    assert len(bridge_logs) == 2 and not any("left unfinished" in log for log in bridge_logs)


@pytest.mark.parametrize("flags, says", [
    (["--graph", "--workers", "0"], "--workers 0: must be >= 1"),  # hung before
    (["--updates-per-step", "-1"], "--updates-per-step -1.0: must be a finite number > 0"),
    (["--gamma", "2"], "--gamma 2.0: must be at most 1"),
    (["--alpha-1", "-1"], "--alpha-1 -1.0: must be a finite number >= 0"),
    (["--temperature", "0"], "--temperature 0.0: must be a finite number > 0"),
    (["--lr", "nan"], "--lr nan: must be a finite number > 0"),
    (["--device", "tpu"], "--device tpu: not a torch device"),
    (["--window", "-1"], "--window -1: must be >= 0"),
    (["--update-span", "32"], "--update-span 32: spans of episodes are for --tune all"),
    ([], "none.pt: no such checkpoint"),  # it left --out holding only .lock (issue 40, point 7)
])
def test_impossible_rl_settings_are_refused_before_anything_runs(flags, says, tmp_path):
    r = cli("last-rl", "--checkpoint", tmp_path / "none.pt", "--level", "BabyAI-GoToLocal-v0", "--out", tmp_path / "o",
            *flags)
    assert r.returncode == 2 and says in r.stderr, r.stderr[-500:]
    assert not (tmp_path / "o").exists()


def test_a_learner_that_diverges_stops_with_the_cause_and_keeps_the_last_finite_policy(bandit_checkpoint, tmp_path):
    from last_ros.models.checkpoint import load_checkpoint

    with pytest.raises(ValueError, match=r"not finite after update .* RL stopped, the policy saved at steps 0 kept"):
        _train(bandit_checkpoint, tmp_path, pay=1.0, lr=1e30, critic_lr=1e30)
    policy = load_checkpoint(tmp_path / "rl" / "checkpoint.pt")
    assert policy["rl"]["steps"] == 0
    assert all(bool(torch.isfinite(v).all()) for v in policy["models"].values() if torch.is_tensor(v))


@pytest.mark.parametrize("what", ["foreign", "unsafe"])
def test_an_rl_state_that_is_not_ours_is_refused_naming_it(bandit_checkpoint, tmp_path, what):
    import pickle

    state = tmp_path / "rl" / "rl_state.pt"
    state.parent.mkdir()
    if what == "foreign":  # a last-train checkpoint put where last-rl keeps its state
        torch.save(torch.load(bandit_checkpoint, weights_only=True), state)
        says = f"{state}: not a last-rl state (no learner, replay, steps, episodes, curve, rng)"
    else:
        state.write_bytes(pickle.dumps({"a": print}, protocol=2))
        says = f"{state}: not a last_ros RL state: it holds Python objects besides tensors"
    with pytest.raises(ValueError) as err:
        _train(bandit_checkpoint, tmp_path, pay=1.0)
    assert str(err.value).startswith(says) and "weights_only" not in str(err.value), str(err.value)
