"""The high-level SAC's maths on hand-made episodes, no environment: the targets keep the intra-option
bookkeeping, spans of episodes give what whole episodes give at their steps, and heads-only updates replay the
same transitions as whole episodes."""

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from conftest import SMALL_MODEL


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
    from last_ros.rl.config import RLConfig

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
    from last_ros.rl.config import RLConfig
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
    from last_ros.rl.config import RLConfig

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
