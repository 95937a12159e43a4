"""Step 4: the high-level SAC. A two-skill bandit where one skill pays is learned; with no reward the policy
stays at the prior; the targets keep the intra-option bookkeeping; a killed last-rl resumes to the same
result, and skill_node runs its policy on the live graph unchanged."""

import csv
import dataclasses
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
    from last_ros.tvi.train import TrainConfig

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
    state["models"]["p.k_head.2.bias"] += 1.0  # another p, under the same path
    torch.save(state, ckpt)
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


def _episode(n: int, terminated: bool, G) -> dict:
    """A replay record of n random steps over skills 0 and 2 (of 3), rewards 0 .. n-1 (each step's index)."""
    return {"images": torch.randint(0, 3, (n + 1, 7, 7, 3), dtype=torch.uint8),
            "directions": torch.randint(0, 4, (n + 1,)), "actions": torch.randint(0, 7, (n,)),
            "skills": torch.tensor([0, 0, 2, 2, 0] * (n // 5 + 1))[:n], "rewards": torch.arange(n).float(),
            "terminated": terminated, "goal": G}


@pytest.mark.parametrize("n_step", [1, 3])
def test_targets_keep_the_intra_option_bookkeeping(n_step):
    """y_t = r_t + gamma U(h_t+1, k_t) by hand, from the networks' own outputs: the skill of step t is the one
    in force on arrival at t+1; the first step must choose; a terminated episode stops, a time limit does not.
    With n steps: R_t = sum_i<n' gamma^i r_t+i, then gamma^n' U(h_t+n', k_t+n'-1), n' cut at the episode's end."""
    from last_ros.models.transformers import CausalEncoder, ModelConfig
    from last_ros.models.transformers import previous_skill
    from last_ros.rl import HighLevelSAC, collate_episodes
    from last_ros.rl.loop import RLConfig

    torch.manual_seed(1)
    p = CausalEncoder(ModelConfig(**SMALL_MODEL, K=3, window=16))
    coef = RLConfig(alpha_1=0.5, alpha_2=0.3, gamma=0.9, temperature=2.0, n_step=n_step)
    sac = HighLevelSAC(p, [0, 2], coef)
    for t in sac.targets:  # Q heads away from 0, so every term counts
        torch.nn.init.normal_(t.k_head[-1].bias)
    with torch.no_grad():
        sac.actor.k_head[-1].bias.add_(torch.tensor([0.5, 0.0, -0.5]))
    G = F.normalize(torch.randn(384), dim=0)
    batch = collate_episodes([_episode(5, True, G), _episode(3, False, G)], 3, "cpu")
    y = sac.targets_of(batch)
    inputs = {k: batch[k] for k in ("images", "directions", "actions", "G")} | {"mask": batch["net_mask"]}
    k_prev = previous_skill(F.one_hot(batch["k"], 3).float())
    allowed = torch.tensor([True, False, True])
    with torch.no_grad():
        ab, ak = sac.actor(inputs, k_prev)
        pb, pk = sac.prior(inputs, k_prev)
        q = torch.min(*[t(inputs, k_prev)[1] for t in sac.targets])
    c = sac.coef
    for b, (n, term) in enumerate([(5, True), (3, False)]):
        for t in range(n):
            ahead = min(n_step, n - t)
            s = t + ahead  # arriving at step t+n' with the skill of step t+n'-1 in force
            pi_b, pr_b = ab[b, s].softmax(-1), pb[b, s].softmax(-1)
            pi_k = ak[b, s].masked_fill(~allowed, -1e9).softmax(-1)
            pr_k = pk[b, s].masked_fill(~allowed, -1e9).softmax(-1)
            kl_k = sum(pi_k[j] * (pi_k[j] / pr_k[j]).log() for j in (0, 2))
            kl_b = (pi_b * (pi_b / pr_b).log()).sum()
            switch = pi_k[0] * q[b, s, 0] + pi_k[2] * q[b, s, 2] - c.temperature * c.alpha_1 * kl_k
            k_in = int(batch["k"][b, s - 1])
            u = pi_b[0] * q[b, s, k_in] + pi_b[1] * switch - c.temperature * c.alpha_2 * kl_b
            cut = term and s == n
            rewards = sum(c.gamma ** i * float(t + i) for i in range(ahead))  # r_t = t in _episode
            want = rewards + (0.0 if cut else c.gamma ** ahead * float(u))
            assert abs(y[b, t].item() - want) < 1e-5, (b, t, y[b, t].item(), want)


def test_spans_of_episodes_give_what_whole_episodes_give_at_their_steps():
    """--update-span: a span with the history the attention window lets reach it gives the whole episode's
    distributions, Q values and targets at every step of the span (first steps, n-step returns, terminated
    and time-limited ends included), and one step less of history does not."""
    from last_ros.models.transformers import CausalEncoder, ModelConfig
    from last_ros.rl import HighLevelSAC, Replay, collate_episodes
    from last_ros.rl.loop import RLConfig
    from last_ros.rl.replay import collate_spans

    torch.manual_seed(3)
    p = CausalEncoder(ModelConfig(**{**SMALL_MODEL, "n_layers": 2}, K=3, window=4))
    sac = HighLevelSAC(p, [0, 2], RLConfig(alpha_1=0.5, alpha_2=0.3, gamma=0.9, temperature=2.0, n_step=3,
                                           update_span=6), tune="all")
    assert sac.context == 2 * (4 - 1) + 1
    for q in (*sac.targets, *sac.critics):  # Q heads away from 0
        torch.nn.init.normal_(q.k_head[-1].bias)
    G = F.normalize(torch.randn(384), dim=0)
    records = [_episode(20, True, G), _episode(17, False, G), _episode(3, True, G)]  # told apart by length
    replay = Replay(1000)
    for r in records:
        replay.add(r)

    def per_step(episodes, batch):
        """[(row, (episode length, step), log pi(beta), log pi(k), Q_1, Q_2 and y there)] at the batch's loss
        steps (r_t = t names the step; an episode may be drawn twice)."""
        with torch.no_grad():
            t = sac._terms(batch)
            y = sac._y(t)
        rows = torch.arange(len(episodes)).unsqueeze(1).expand_as(batch["mask"])[batch["mask"]].tolist()
        steps = batch["rewards"][batch["mask"]].long().tolist()
        return [(row, (len(episodes[row]["actions"]), step),
                 torch.cat([t["log_beta"][i], t["log_k"][i], t["q"][0][i], t["q"][1][i], y[i:i + 1]]))
                for i, (row, step) in enumerate(zip(rows, steps))]

    whole = {name: v for _, name, v in per_step(records, collate_episodes(records, 3, "cpu"))}
    assert len(whole) == 40
    seen, cut = set(), 0
    for _ in range(30):
        episodes = replay.sample(4, sac.generator, by_length=True)
        state = sac.generator.get_state()
        got = per_step(episodes, collate_spans(episodes, 6, sac.context, 3, sac.generator, 3, "cpu"))
        assert 0 < len(got) <= 4 * 6
        for _, name, values in got:
            assert torch.allclose(values, whole[name], atol=1e-5), (name, values, whole[name])
        seen |= {name for _, name, _ in got}
        sac.generator.set_state(state)  # the same spans with one step less of history before them
        batch = collate_spans(episodes, 6, sac.context - 1, 3, sac.generator, 3, "cpu")
        firsts = {}  # each span's first step: where it is late enough, the crop cut its history
        for row, name, values in per_step(episodes, batch):
            firsts.setdefault(row, (name, values))
        cuts = [(name, v) for name, v in firsts.values() if name[1] >= sac.context]
        assert all(not torch.allclose(v, whole[name], atol=1e-5) for name, v in cuts), cuts
        cut += len(cuts)
    assert {(3, 0), (20, 19), (17, 16)} <= seen  # a first step, a terminated end and a time limit's end
    assert cut >= 12
    batch = sac.sample(replay, 4, "cpu")  # what an update replays: 4 spans, only their steps counted
    assert int(batch["mask"].sum()) <= 4 * 6 and batch["mask"].shape[1] <= 6 + sac.context + 3
    sac.update(batch)


def test_heads_only_updates_replay_the_same_transitions_as_whole_episodes():
    """--tune heads stores each step's frozen trunk state and replays single transitions: at the start, where
    the whole-episode critics still have p's trunk, its targets equal the whole-episode ones step for step,
    and one update moves only the heads."""
    from last_ros.models.transformers import CausalEncoder, ModelConfig
    from last_ros.rl import HighLevelSAC, collate_episodes
    from last_ros.rl.loop import RLConfig

    torch.manual_seed(2)
    p = CausalEncoder(ModelConfig(**SMALL_MODEL, K=3, window=16))
    coef = RLConfig(alpha_1=0.5, alpha_2=0.3, gamma=0.9, temperature=2.0, n_step=2)
    whole, heads = (HighLevelSAC(p, [0, 2], coef, tune=t) for t in ("all", "heads"))
    bias = torch.randn(2, 3)
    with torch.no_grad():
        for i in range(2):  # the same Q heads, away from 0
            whole.targets[i].k_head[-1].bias.copy_(bias[i])
            heads.targets[i][-1].bias.copy_(bias[i])
        for sac in (whole, heads):
            sac.actor.k_head[-1].bias.add_(torch.tensor([0.5, 0.0, -0.5]))
    G = F.normalize(torch.randn(384), dim=0)
    records = [_episode(5, True, G), _episode(3, False, G)]
    replay = heads.new_replay(100)
    heads.remember(replay, records)
    assert replay.steps == 8
    batch = collate_episodes(records, 3, "cpu")
    want = whole.targets_of(batch)[batch["mask"]]
    stored = {n: v[:replay.steps] for n, v in replay.data.items()}
    with torch.no_grad():
        got = heads._y(heads._terms(stored))
    assert torch.allclose(got, want, atol=1e-5), (got, want)

    small = heads.new_replay(5)  # a ring: the newest 5 of 8, and then of 16, in a state that reloads
    heads.remember(small, records)
    heads.remember(small, records)
    again = heads.restore_replay(small.state(), "rl_state.pt")
    assert small.steps == again.steps == 5 and small.pos == again.pos
    older = small.state()
    del older["data"]["prior_k"]  # a replay stored before the prior's choices were: refused by name
    with pytest.raises(ValueError, match=r"rl_state.pt: .*older last-rl \(no prior_k\)"):
        heads.restore_replay(older, "rl_state.pt")
    newest = sorted(replay.data["reward"][3:8].tolist())  # the last 5 transitions of the 8
    assert sorted(small.data["reward"].tolist()) == sorted(again.data["reward"].tolist()) == newest

    # a learned temperature (target_kl) rises while the KL cost is above its target and falls while below;
    # it is part of the learner's state
    for target, moves in ((1e-9, "up"), (100.0, "down")):
        tuned = HighLevelSAC(p, [0, 2], dataclasses.replace(coef, target_kl=target), tune="heads")
        tuned.actor.k_head[-1].bias.data.add_(torch.tensor([0.5, 0.0, -0.5]))  # a KL from the prior above 0
        for _ in range(3):
            terms = tuned.update(tuned.sample(replay, 16, "cpu"))
        assert terms["kl_cost"] > 0 and (terms["temperature"] > 2.0) == (moves == "up"), (target, terms)
        again = HighLevelSAC(p, [0, 2], dataclasses.replace(coef, target_kl=target), tune="heads")
        again.load(tuned.state())
        assert again.temperature == tuned.temperature
    assert heads.update(heads.sample(replay, 16, "cpu"))["temperature"] == 2.0  # fixed without a target

    trunk = {n: w.clone() for n, w in heads.actor.trunk.state_dict().items()}
    heads.update(heads.sample(replay, 16, "cpu"))
    assert all(torch.equal(w, trunk[n]) for n, w in heads.actor.trunk.state_dict().items())
    assert not torch.equal(heads.actor.k_head[-1].weight, heads.prior.k_head[-1].weight)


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
    try:  # Ctrl-C: one line that says what is kept, no traceback
        wait_for(lambda: (cut / "rl_state.pt").exists() and saved() > 120, 300, "a state saved past the first "
                 "evaluation", interval=0.05)
        proc.send_signal(signal.SIGSTOP)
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
    assert r.returncode == 2 and f"{cutshort / 'rl_state.pt'}: not a readable RL state" in r.stderr, r.stderr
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
    and each skill node reads the policy again as the learner rewrites it."""
    r = subprocess.run(["last-rl", "--checkpoint", str(checkpoints["last"]), "--level", EVAL_LEVEL, "--graph",
                        "--workers", "2", "--steps", "200", "--envs", "4", "--eval-every", "100", "--eval-episodes",
                        "4", "--updates-per-step", "0.1", "--batch", "4", "--out", str(tmp_path / "g")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    state = torch.load(tmp_path / "g" / "rl_state.pt", weights_only=True)
    assert state["steps"] >= 200 and state["learner"]["updates"] > 0 and state["episodes"] >= 4
    skill_logs = [p.read_text() for p in (tmp_path / "g" / "logs").glob("skill_node_*.log")]
    assert len(skill_logs) == 2 and all("reloads of" in log for log in skill_logs)
    assert any(int(log.rsplit("; ", 1)[1].split()[0]) > 0 for log in skill_logs)  # a new policy was taken up
    from last_ros.data import load_trajectories
    seeds = {t.provenance.seed for t in load_trajectories(tmp_path / "g" / "bags")}
    from last_ros.envs.levels import rl_seeds
    assert seeds <= set(rl_seeds(EVAL_LEVEL, 0, 1000))  # training seeds, never evaluation ones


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
])
def test_impossible_rl_settings_are_refused_before_anything_runs(flags, says, tmp_path):
    r = cli("last-rl", "--checkpoint", tmp_path / "none.pt", "--level", "BabyAI-GoToLocal-v0", "--out", tmp_path / "o",
            *flags)
    assert r.returncode == 2 and says in r.stderr, r.stderr[-500:]
    assert not (tmp_path / "o").exists()
