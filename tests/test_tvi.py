"""Step 2: the objective's terms against the paper, the constraint, masks, gradients,
warm-up, overfitting, resuming and checkpoint errors."""


import pytest
import torch
import torch.nn.functional as F

from last_ros.models.transformers import (N_COLOURS, N_OBJECTS, N_STATES, CausalEncoder, GridEncoder, ModelConfig,
                                          Policy, VariationalEncoder)
from last_ros.models import methods
from last_ros.tvi.data import Vocabulary, collate, episodes
from last_ros.tvi import objective
from last_ros.tvi.objective import HeldSkills, held_stepwise, love_compression, mdl_loss, sample_skills
from last_ros.models.checkpoint import CheckpointError, build_models, load_checkpoint, save_checkpoint
from last_ros.models.transformers import previous_skill
from last_ros.tvi.loss import losses
from last_ros.tvi.config import TrainConfig
from last_ros.tvi.train import train

SMALL = dict(d_modality=16, d_model=32, n_layers=1, n_heads=2, K=8, d_cell=4)


@pytest.fixture(scope="module")
def batch_data(segmented):
    from last_ros.data import load_trajectories

    trajs = load_trajectories(segmented, segmentation="rules")
    vocab = Vocabulary.build([t.goal for t in trajs] + [x for t in trajs for x in t.g])
    return episodes(trajs, vocab), torch.from_numpy(vocab.vectors)


# -- App. E ----------------------------------------------------------------------------

@pytest.mark.parametrize("k_prev, expected", [(0, 0.3502), (2, 0.1538)])
def test_mdl_matches_the_appendix(k_prev, expected):
    q = torch.tensor([[[0.1, 0.2, 0.7]]])
    prev = F.one_hot(torch.tensor([[k_prev]]), 3).float()
    got = mdl_loss(q, torch.tensor([[0.1]]), prev, torch.ones(1, 1, dtype=torch.bool))
    assert round(got.item(), 4) == expected  # 0.1538, not the paper's printed 0.20 (paper-notes.md)


def test_love_matches_the_appendix():
    q = torch.tensor([[[0.1, 0.2, 0.7]]])
    assert round(love_compression(q, torch.tensor([[0.1]]), torch.ones(1, 1, dtype=torch.bool)).item(), 4) == 0.0802


# -- the constraint (Eq. 4) --------------------------------------------------------------

def _check_constrained(beta, k, beta_bar, mask):
    assert (beta[:, 0] == 1).all()
    assert ((beta[:, 1:] == 1) <= (beta_bar[:, 1:] == 1)).all()  # no boundary where beta_bar = 0
    ids = k.argmax(-1)
    same = ids[:, 1:] == ids[:, :-1]
    assert (same | beta[:, 1:].bool() | ~mask[:, 1:]).all()  # k held between boundaries


def test_no_boundary_where_beta_bar_is_zero_for_q(batch_data):
    eps, table = batch_data
    cfg = ModelConfig(**SMALL)
    batch = collate(eps, table)
    q = VariationalEncoder(cfg)
    torch.manual_seed(0)
    for _ in range(20):
        q_beta, q_k = q(batch)
        q_beta = q_beta + torch.tensor([-5.0, 5.0])  # q wants a boundary everywhere
        beta, k = sample_skills(q_beta, q_k, batch["beta_bar"], batch["mask"])
        _check_constrained(beta, k, batch["beta_bar"], batch["mask"])
    free, _ = sample_skills(q_beta, q_k, batch["beta_bar"], batch["mask"], constrained=False)
    assert ((free == 1) & (batch["beta_bar"] == 0) & batch["mask"]).any()  # the ablation lifts it


# Eq. 4's hold a step at a time, in HeldSkills' place (what sample_skills computed before issue 41)
STEPWISE = type("Stepwise", (), {"apply": staticmethod(held_stepwise)})


@pytest.mark.parametrize("T", [1, 2, 7, 40, 293])
@pytest.mark.parametrize("constrained", [True, False])
def test_the_closed_form_hold_is_the_stepwise_one(T, constrained, monkeypatch):
    """sample_skills' k (HeldSkills) against Eq. 4's hold a step at a time (the form before issue 41), on
    the same Gumbel draws: k equal, and the gradients of a loss that reads k at every step and through its
    running sum (so later steps pass gradient back across boundaries) equal within float rounding, to the
    beta and k logits; padded rows, a given hard_k and an episode of the longest demonstration's length."""
    g = torch.Generator().manual_seed(T)
    B, K = 6, 9
    beta_logits = torch.randn(B, T, 2, generator=g, requires_grad=True)
    k_logits = torch.randn(B, T, K, generator=g, requires_grad=True)
    beta_bar = (torch.rand(B, T, generator=g) < 0.4).long()
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[:2, T // 2 + 1:] = False
    w, w_beta = torch.randn(B, T, K, generator=g), torch.randn(B, T, generator=g)
    hard = F.one_hot(torch.randint(0, K, (B, T), generator=g), K).float()
    for hard_k in (None, hard):
        out = {}
        for name, held in (("closed", HeldSkills), ("stepwise", STEPWISE)):
            monkeypatch.setattr(objective, "HeldSkills", held)
            torch.manual_seed(0)
            beta, k = sample_skills(beta_logits, k_logits, beta_bar, mask, 0.7, constrained, hard_k)
            loss = (k * w).sum() + (beta * w_beta).sum() + 0.1 * (k.cumsum(1) ** 2 * w).sum()
            grads = torch.autograd.grad(loss, (beta_logits, k_logits), allow_unused=True)
            out[name] = (beta, k, *(torch.zeros(1) if x is None else x for x in grads))
        (b1, k1, gb1, gk1), (b2, k2, gb2, gk2) = out["closed"], out["stepwise"]
        assert torch.equal(b1, b2) and torch.equal(k1, k2)
        _check_constrained(b1, k1, beta_bar if constrained else torch.ones_like(beta_bar), mask)
        for new, old in ((gb1, gb2), (gk1, gk2)):
            assert torch.allclose(new, old, rtol=1e-5, atol=1e-6 * old.abs().max().item()), (new - old).abs().max()
        assert (gb2.abs().max() > 0) == (T > 1) and (gk2.abs().max() > 0) == (hard_k is None)


# -- padding and masks ---------------------------------------------------------------------

def test_padding_changes_nothing_on_real_steps(batch_data):
    eps, table = batch_data
    cfg = ModelConfig(**SMALL)
    short = min(eps, key=len)
    long_ = max(eps, key=len)
    assert len(short) < len(long_)
    alone, padded = collate([short], table), collate([short, long_], table)
    n = len(short)
    torch.manual_seed(1)
    q, p, pi = VariationalEncoder(cfg).eval(), CausalEncoder(cfg).eval(), Policy(cfg).eval()
    k = F.one_hot(torch.randint(0, cfg.K, (1, n)), cfg.K).float()
    kp = torch.cat([k, torch.zeros(1, len(long_) - n, cfg.K)], 1)
    k2 = torch.cat([kp, F.one_hot(torch.randint(0, cfg.K, (1, len(long_))), cfg.K).float()], 0)
    with torch.no_grad():
        for a, b in zip(q(alone), q(padded)):
            assert torch.allclose(a[0], b[0, :n], atol=1e-5)
        for a, b in zip(p(alone, previous_skill(k)), p(padded, previous_skill(k2))):
            assert torch.allclose(a[0], b[0, :n], atol=1e-5)
        assert torch.allclose(pi(alone, k)[0], pi(padded, k2)[0, :n], atol=1e-5)
    # and the loss ignores padded steps: garbage there changes nothing
    model = build_models(methods.get("last-no-mdl"), cfg)
    cfg_t = TrainConfig()
    torch.manual_seed(2)
    base, _ = losses(model, padded, methods.get("last-no-mdl"), cfg_t, False)
    garbage = dict(padded)
    garbage["actions"] = padded["actions"].clone()
    garbage["actions"][0, n:] = 5
    torch.manual_seed(2)
    again, _ = losses(model, garbage, methods.get("last-no-mdl"), cfg_t, False)
    assert torch.allclose(base, again)


def test_beta_logit_scale_softens_q_beta_only(batch_data):
    eps, table = batch_data
    batch = collate(eps, table)
    torch.manual_seed(4)
    q = VariationalEncoder(ModelConfig(**SMALL)).eval()
    soft = VariationalEncoder(ModelConfig(**SMALL, beta_logit_scale=0.01)).eval()
    soft.load_state_dict(q.state_dict())
    with torch.no_grad():
        (b1, k1), (b2, k2) = q(batch), soft(batch)
    assert torch.allclose(b2, 0.01 * b1) and torch.equal(k1, k2)


# -- gradients and warm-up ----------------------------------------------------------------

def _grads(model):
    return {n: (p.grad.clone() if p.grad is not None else None) for n, p in model.named_parameters()}


def test_every_module_gets_gradients(batch_data):
    eps, table = batch_data
    cfg = ModelConfig(**SMALL)
    method = methods.get("last")
    model = build_models(method, cfg)
    loss, _ = losses(model, collate(eps, table), method, TrainConfig(kl_weight=1.0), compress=True)
    loss.backward()
    for name in ("q", "p", "pi"):
        grads = [p.grad for p in model[name].parameters()]
        assert all(g is not None for g in grads), name
        assert sum(g.abs().sum().item() for g in grads) > 0, name
    for head in ("beta_head", "k_head"):
        assert getattr(model["q"], head)[-1].weight.grad.abs().sum() > 0


def test_no_mdl_gradient_reaches_q_during_warm_up(batch_data):
    eps, table = batch_data
    cfg = ModelConfig(**SMALL)
    batch = collate(eps, table)
    model = build_models(methods.get("last"), cfg)
    grads = {}
    for tag, name, compress in [("warm-up", "last", False), ("no mdl", "last-no-mdl", False), ("after", "last", True)]:
        model.zero_grad()
        torch.manual_seed(3)
        loss, terms = losses(model, batch, methods.get(name), TrainConfig(lam=1.0), compress)
        loss.backward()
        grads[tag] = _grads(model["q"])
    assert "mdl" in terms
    for n, g in grads["warm-up"].items():
        assert torch.equal(g, grads["no mdl"][n]), n  # the MDL term adds nothing to q's gradient
    assert any(not torch.equal(g, grads["after"][n]) for n, g in grads["warm-up"].items())


# -- the grid encoder ---------------------------------------------------------------------------

def every_cell_value(B=6, T=12):
    """Grids that hold every value of every channel in every cell, and every direction."""
    g = torch.Generator().manual_seed(0)
    images = torch.stack([torch.randint(0, n, (B, T, 7, 7), generator=g) for n in (N_OBJECTS, N_COLOURS, N_STATES)], -1)
    for c, n in enumerate((N_OBJECTS, N_COLOURS, N_STATES)):
        images[0, :n, :, :, c] = torch.arange(n)[:, None, None]
    return images, torch.arange(B * T).remainder(4).view(B, T)


@pytest.mark.parametrize("size", ["default", "paper"])
def test_the_grid_table_is_the_written_out_encoder(size):
    """Its output and every parameter's gradient equal the concatenated-embeddings form within float
    rounding (issue 41: the same objective, a fifth of a training step less)."""
    torch.manual_seed(0)
    grid = GridEncoder(ModelConfig.paper() if size == "paper" else ModelConfig())
    images, directions = every_cell_value()
    out = grid(images, directions)
    ref = grid.written_out(images, directions)
    assert out.shape == ref.shape and torch.allclose(out, ref, rtol=1e-5, atol=1e-6), (out - ref).abs().max()
    weights = torch.randn_like(out)
    new = torch.autograd.grad((out * weights).sum(), list(grid.parameters()))
    old = torch.autograd.grad((ref * weights).sum(), list(grid.parameters()))
    for (name, _), a, b in zip(grid.named_parameters(), new, old):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * b.abs().max().item()), (name, (a - b).abs().max())


def test_two_epochs_train_as_before_issue_41(segmented, tmp_path, monkeypatch):
    """A 2-epoch training as last-train runs it and as it ran before issue 41 (the grid encoder written out,
    the skills held a step at a time, torch's gradient clipping): its metrics, epoch by epoch, and its
    weights agree within float rounding (the path the checkpoints before issue 41 were trained on)."""
    import torch.nn as nn

    from last_ros.tvi.optim import FlatAdamW

    quiet = dict(progress=False, log=lambda *_: None)
    cfg = dict(val_fraction=0.3, lam=0.1)
    table = train(_cfg(segmented, tmp_path / "table", **cfg), **quiet)
    monkeypatch.setattr(GridEncoder, "forward", GridEncoder.written_out)
    monkeypatch.setattr(objective, "HeldSkills", STEPWISE)
    monkeypatch.setattr(FlatAdamW, "clip_grad_norm_", lambda opt, m: nn.utils.clip_grad_norm_(opt.params, m))
    ref = train(_cfg(segmented, tmp_path / "written", **cfg), **quiet)
    for a, b in zip(table["history"], ref["history"]):
        for k, v in b.items():
            if k != "seconds":
                assert a[k] == pytest.approx(v, rel=1e-4, abs=1e-5), (a["epoch"], k)
    # Adam divides each gradient by its own running scale, so where a gradient is at rounding level (the
    # key biases, which attention nearly ignores) rounding becomes a step; a tenth of one (lr 1e-3) at most
    new, old = table["models"].state_dict(), ref["models"].state_dict()
    far = {n: (new[n] - old[n]).abs().max().item() for n in old if not torch.allclose(new[n], old[n], rtol=1e-4, atol=1e-4)}
    assert not far, far
    assert table["kept_skills"] == ref["kept_skills"]


# -- the optimizer ------------------------------------------------------------------------------

def _steps(models, opt, batch, method, seeds):
    import torch.nn as nn

    for seed in seeds:
        torch.manual_seed(seed)
        loss, _ = losses(models, batch, method, TrainConfig(), compress=True)
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(models.parameters(), 1.0)
        opt.step()


@pytest.mark.parametrize("name", ["last", "lisa"])
def test_flat_adamw_is_torchs_adamw_to_the_bit_and_their_states_resume_each_other(batch_data, name):
    """Weights, moments and steps equal to the bit after 6 steps of each; a state dict of either, loaded
    into the other, goes on as the uninterrupted run (checkpoints from before FlatAdamW resume). LISA never
    runs q's heads: they stay as built, with no optimizer state, as under torch's AdamW."""
    import copy

    from last_ros.tvi.optim import FlatAdamW

    eps, table = batch_data
    method = methods.get(name)
    batch = collate(eps, table)
    torch.manual_seed(0)
    built = build_models(method, ModelConfig(**SMALL))
    ours, theirs = copy.deepcopy(built), copy.deepcopy(built)
    o_ours = FlatAdamW(ours.parameters(), lr=1e-3)
    o_theirs = torch.optim.AdamW(theirs.parameters(), lr=1e-3, foreach=True)
    _steps(ours, o_ours, batch, method, range(6))
    _steps(theirs, o_theirs, batch, method, range(6))
    a, b = ours.state_dict(), copy.deepcopy(theirs.state_dict())  # (theirs steps on below)
    assert all(torch.equal(a[n], b[n]) for n in a)
    sa, sb = o_ours.state_dict(), o_theirs.state_dict()
    assert sa["param_groups"] == sb["param_groups"] and sorted(sa["state"]) == sorted(sb["state"])
    assert all(torch.equal(sa["state"][i][k], sb["state"][i][k]) for i in sb["state"] for k in sb["state"][i])
    if name == "lisa":
        assert torch.equal(ours["q"].k_head[0].weight, built["q"].k_head[0].weight)
        assert len(sb["state"]) < len(list(built.parameters()))
    # each resumed from the other's state: on as one run (its models and optimizer from their state dicts)
    for resumed_opt, state in ((FlatAdamW, sb), (torch.optim.AdamW, sa)):
        m = copy.deepcopy(built)
        m.load_state_dict(b)
        opt = resumed_opt(m.parameters(), lr=1e-3)
        opt.load_state_dict(copy.deepcopy(state))
        _steps(m, opt, batch, method, range(6, 9))
        if resumed_opt is FlatAdamW:
            _steps(theirs, o_theirs, batch, method, range(6, 9))
        final = m.state_dict()
        assert all(torch.equal(final[n], theirs.state_dict()[n]) for n in final), resumed_opt.__name__


@pytest.mark.parametrize("max_norm", [1e-3, 1e3])
def test_clipping_the_flat_gradient_is_torchs_clipping(batch_data, max_norm):
    """FlatAdamW.clip_grad_norm_ against torch.nn.utils.clip_grad_norm_ on the same gradients, clipping
    (max_norm 1e-3) and not (1e3): the norm and every parameter's gradient after, and the step that
    follows, equal within float rounding."""
    import copy

    import torch.nn as nn

    from last_ros.tvi.optim import FlatAdamW

    eps, table = batch_data
    method = methods.get("last")
    batch = collate(eps, table)
    torch.manual_seed(0)
    built = build_models(method, ModelConfig(**SMALL))
    runs = {}
    for name in ("flat", "torch"):
        models = copy.deepcopy(built)
        opt = FlatAdamW(models.parameters(), lr=1e-3)
        torch.manual_seed(1)
        loss, _ = losses(models, batch, method, TrainConfig(), compress=True)
        loss.backward()
        norm = opt.clip_grad_norm_(max_norm) if name == "flat" else nn.utils.clip_grad_norm_(models.parameters(), max_norm)
        grads = [p.grad.clone() for p in models.parameters()]
        opt.step()
        runs[name] = norm, grads, models.state_dict()
    (n1, g1, w1), (n2, g2, w2) = runs["flat"], runs["torch"]
    assert n1.item() == pytest.approx(n2.item(), rel=1e-5) and (n2.item() > max_norm) == (max_norm < 1)
    assert all(torch.allclose(a, b, rtol=1e-5, atol=1e-7 * max(1.0, b.abs().max().item())) for a, b in zip(g1, g2))
    assert all(torch.allclose(w1[k], w2[k], rtol=1e-5, atol=1e-6) for k in w2)


# -- training -------------------------------------------------------------------------------

def _cfg(bag, out, **kw):
    small = {k: v for k, v in SMALL.items() if k != "K"}
    return TrainConfig(bags=[str(bag)], out=str(out), warmup=0.5, K=8, model=small,
                       **{"epochs": 2, "lr": 1e-3, "val_fraction": 0.0, **kw})


@pytest.mark.slow
def test_a_few_trajectories_overfit(segmented, tmp_path):
    result = train(_cfg(segmented, tmp_path, epochs=80, batch_size=6, lam=0.01, lr=3e-3), progress=False,
                   log=lambda *_: None)
    last = result["history"][-1]
    assert last["acc_q"] >= 0.99, last  # 1.0 over its last 20 epochs (60 reach it at epoch 47)
    assert last["skills_used"] >= 1 and result["kept_skills"]


def test_resume_gives_the_same_result_as_an_uninterrupted_run(segmented, tmp_path):
    quiet = dict(progress=False, log=lambda *_: None)
    whole = train(_cfg(segmented, tmp_path / "whole", epochs=3), **quiet)
    train(_cfg(segmented, tmp_path / "cut", epochs=1), **quiet)  # as if killed after epoch 1's checkpoint
    # written by a last-train from before segments_llm was renamed: resumed under today's names
    cut = tmp_path / "cut" / "checkpoint.pt"
    state = load_checkpoint(cut)
    state["history"] = [{("segments_llm" if k == "segments_initial" else k): v for k, v in r.items()}
                        for r in state["history"]]
    save_checkpoint(cut, state)
    resumed = train(_cfg(segmented, tmp_path / "cut", epochs=3), **quiet)
    a, b = whole["models"].state_dict(), resumed["models"].state_dict()
    assert all(torch.equal(a[n], b[n]) for n in a)
    assert whole["history"] == [{**r, "seconds": w["seconds"]} for r, w in zip(resumed["history"], whole["history"])]


@pytest.mark.parametrize("name", sorted(methods.METHODS))
def test_every_method_trains_and_evaluates(segmented, tmp_path, name):
    result = train(_cfg(segmented, tmp_path, method=name, epochs=1, val_fraction=0.3), progress=False,
                   log=lambda *_: None)
    row = result["history"][0]
    assert row["nll"] > 0
    m = methods.get(name)
    assert m.compression is None or m.compression in row
    assert bool(result["kept_skills"]) == m.skills
    assert ("segments" in row and "switch_p" in row) == m.skills  # BC: no empty skill columns and panels


def test_corrupt_or_foreign_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "none.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match=f"{junk}: not a loadable checkpoint"):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="not a last_ros TVI checkpoint"):
        load_checkpoint(foreign)

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "last_ros.tvi/1", "x": Evil()}, evil)
    with pytest.raises(CheckpointError) as refused:
        load_checkpoint(evil)  # weights_only=True refuses arbitrary objects
    text = str(refused.value)
    assert text.startswith(f"{evil}: not a last_ros checkpoint") and "will not be loaded" in text
    assert "weights_only=False" not in text  # not torch's advice to load it anyway


def _episode_queue_through_slots(net, eps, table, n_slots, k_of, beta_of=None):
    """Run episodes back to back through `n_slots` cached slots, as the evaluator does (ragged: each slot
    at its own step); yield (episode index, t, step outputs) for every step. `beta_of(i)` (T,): where a
    skill begins, for a skill-scoped pi."""
    from last_ros.models.transformers import KVCache

    batch = {i: collate([e], table) for i, e in enumerate(eps)}
    cache = KVCache(net.trunk, n_slots)
    queue, running = list(range(len(eps))), [None] * n_slots  # running[s] = [episode, t]
    while queue or any(running):
        for s in range(n_slots):
            if running[s] is None and queue:
                running[s] = [queue.pop(0), 0]
                cache.reset(s)
        live = [s for s in range(n_slots) if running[s] is not None]
        if not live:
            break
        # every slot steps (idle ones on dummy input, as in the evaluator); only live ones are checked
        idx = [(running[s][0], running[s][1]) if running[s] else (0, 0) for s in range(n_slots)]
        img = torch.stack([batch[i]["images"][0, t] for i, t in idx])
        dirs = torch.stack([batch[i]["directions"][0, t] for i, t in idx])
        G = torch.stack([batch[i]["G"][0] for i, _ in idx])
        with torch.no_grad():
            if isinstance(net, CausalEncoder):
                a_prev = torch.stack([batch[i]["actions"][0, t - 1] if t else torch.tensor(net.cfg.n_actions)
                                      for i, t in idx])
                out = net.step(cache, img, dirs, a_prev, torch.stack([k_of(i)[t] for i, t in idx]), G)
            else:
                beta = torch.stack([beta_of(i)[t] for i, t in idx]) if beta_of else None
                out = (net.step(cache, img, dirs, G, torch.stack([k_of(i)[t] for i, t in idx]), beta),)
        for s in live:
            i, t = running[s]
            yield i, t, [o[s] for o in out]
            running[s][1] += 1
            if running[s][1] == len(eps[i]):
                running[s] = None


@pytest.mark.parametrize("window, layers", [(512, 1), (7, 1), (7, 2)])
def test_cached_steps_equal_the_batch_forward_pass(batch_data, window, layers):
    """KV-cached steps of ragged episodes in shared slots give the batch forward's outputs at every step,
    within the window and past it (window 7: most steps of these episodes see a cut history; with two
    layers, the second attends to states that the first computed under its own window)."""
    eps, table = batch_data
    cfg = ModelConfig(**{**SMALL, "n_layers": layers}, window=window)
    torch.manual_seed(5)
    p, pi = CausalEncoder(cfg).eval(), Policy(cfg).eval()
    ks = {i: F.one_hot(torch.randint(0, cfg.K, (len(e),)), cfg.K).float() for i, e in enumerate(eps)}
    want = {}
    with torch.no_grad():
        for i, e in enumerate(eps):
            b = collate([e], table)
            pb, pk = p(b, previous_skill(ks[i][None]))
            want[i] = (pb[0], pk[0], pi(b, ks[i][None])[0])
    assert max(len(e) for e in eps) > window or window == 512
    checked = 0
    for i, t, (b, k) in _episode_queue_through_slots(p, eps, table, 3, lambda i: previous_skill(ks[i][None])[0]):
        assert torch.allclose(b, want[i][0][t], atol=1e-5) and torch.allclose(k, want[i][1][t], atol=1e-5), (i, t)
        checked += 1
    for i, t, (a,) in _episode_queue_through_slots(pi, eps, table, 2, lambda i: ks[i]):
        assert torch.allclose(a, want[i][2][t], atol=1e-5), (i, t)
    assert checked == sum(len(e) for e in eps)


@pytest.mark.parametrize("window", [512, 7])
def test_a_skill_scoped_pi_sees_only_its_skill_step_by_step_as_in_the_batch(batch_data, window):
    """pi_history="skill": the batch pass's segment mask and the cache reset at each beta_t = 1 give the
    same actions at every step; and the steps before a skill began change nothing after it."""
    eps, table = batch_data
    cfg = ModelConfig(**SMALL, window=window, pi_history="skill")
    torch.manual_seed(6)
    pi = Policy(cfg).eval()
    ks = {i: F.one_hot(torch.randint(0, cfg.K, (len(e),)), cfg.K).float() for i, e in enumerate(eps)}
    betas = {i: torch.rand(len(e)) < 0.3 for i, e in enumerate(eps)}
    for b in betas.values():
        b[0] = True
    with torch.no_grad():
        want = {i: pi(collate([e], table), ks[i][None], betas[i][None])[0] for i, e in enumerate(eps)}
    for i, t, (a,) in _episode_queue_through_slots(pi, eps, table, 2, lambda i: ks[i], lambda i: betas[i]):
        assert torch.allclose(a, want[i][t], atol=1e-5), (i, t)
    # scoped: changing the observations before a skill's start leaves its steps as they were
    i = max(range(len(eps)), key=lambda j: len(eps[j]))
    start = int(betas[i].nonzero()[-1])
    b = collate([eps[i]], table)
    b["images"][0, :start] = 0
    with torch.no_grad():
        scoped = pi(b, ks[i][None], betas[i][None])[0]
        full = Policy(ModelConfig(**SMALL, window=window)).eval()
    assert start > 0 and torch.allclose(scoped[start:], want[i][start:], atol=1e-5)
    assert not torch.allclose(scoped[:start], want[i][:start], atol=1e-5)
    with pytest.raises(ValueError, match="needs beta"):
        pi(b, ks[i][None])
    assert not full.skill_scoped and pi.skill_scoped
    with pytest.raises(ValueError, match="pi_history 'skills'"):
        Policy(ModelConfig(**SMALL, pi_history="skills"))


@pytest.mark.slow
def test_an_episode_far_past_the_training_length_runs_at_flat_cost(batch_data):
    """3,456 steps (BossLevel's limit) with a window of 16: no position table to run out of, finite
    outputs, and the cache never grows past the window."""
    from last_ros.models.transformers import KVCache

    eps, table = batch_data
    cfg = ModelConfig(**SMALL, window=16)
    pi = Policy(cfg).eval()
    cache = KVCache(pi.trunk, 1)
    e = eps[0]
    G = collate([e], table)["G"]
    k = F.one_hot(torch.tensor([3]), cfg.K).float()
    with torch.no_grad():
        for t in range(3456):
            out = pi.step(cache, torch.as_tensor(e.images[t % len(e)][None]).long(),
                          torch.tensor([int(e.directions[t % len(e)])]), G, k)
            assert torch.isfinite(out).all(), t
    assert cache.length.item() == 3456 and cache.k.shape[3] == 16


def test_rollout_of_p_is_its_own_greedy_decisions(batch_data):
    from last_ros.agent import replay_high_level

    eps, table = batch_data
    cfg = ModelConfig(**SMALL)
    torch.manual_seed(6)
    p = CausalEncoder(cfg).eval()
    batch = collate(eps[:3], table)
    beta, k = replay_high_level(p, batch)
    # step by step, the slow way: full batch passes on the choices so far
    T = batch["mask"].shape[1]
    ks, betas = torch.zeros_like(k), torch.zeros_like(beta)
    with torch.no_grad():
        for t in range(T):
            p_beta, p_k = p(batch, previous_skill(F.one_hot(ks, cfg.K).float()))
            switch = p_beta[:, t].argmax(-1).bool() | (t == 0)
            betas[:, t] = switch.long()
            ks[:, t] = torch.where(switch, p_k[:, t].argmax(-1), ks[:, t - 1] if t else ks[:, 0])
    m = batch["mask"]
    assert torch.equal(k * m, ks * m) and torch.equal(beta * m, betas * m)
    assert (beta[:, 0] == 1).all()


def test_code_length_against_fitted_priors():
    """mdl_prior by hand: s = (1, 0.5, 0), q = ((.5, .5), (1, 0), (0, 1)); rho = 0.25, pbar = (2/3, 1/3):
    beta codes 0.8370 + 0.2877, skill codes 0.7520 + 0.2027 + 0: 2.0794 nats."""
    from last_ros.tvi.objective import mdl_prior

    q = torch.tensor([[[0.5, 0.5], [1.0, 0.0], [0.0, 1.0]]])
    got = mdl_prior(q, torch.tensor([[1.0, 0.5, 0.0]]), torch.ones(1, 3, dtype=torch.bool))
    assert round(got.item(), 4) == 2.0794
    # A sure q still pays for its segments: more switches between the same skills cost more bits,
    # where App. E's entropy is 0 for both.
    sure = F.one_hot(torch.tensor([[0, 1, 0, 1, 0, 1]]), 2).float()
    mask = torch.ones(1, 6, dtype=torch.bool)
    few, many = torch.tensor([[1.0, 0, 0, 1, 0, 0]]), torch.tensor([[1.0, 1, 1, 1, 1, 1]])
    assert mdl_prior(sure, many, mask) > mdl_prior(sure, few, mask) > 0
    prev = F.pad(sure[:, :-1], (0, 0, 1, 0))
    assert mdl_loss(sure, many, prev, mask).item() == pytest.approx(0, abs=1e-6)


def test_lisas_codebook_restarts_codes_no_segment_picks():
    """Segment encodings in 4 clusters that share a large common part, far from the codes' start (as the
    trunk's features are): without restarts one code takes every segment (LISA's codebook collapsed onto
    one skill in the Table 1 run); with them each cluster gets its own code."""
    from last_ros.models.codebook import SkillCodebook

    torch.manual_seed(0)
    centres = 8 * torch.ones(16) + torch.randn(4, 16)
    used = {}
    for restart_below in (0.0, 0.1):
        book = SkillCodebook(10, 16, restart_below=restart_below).train()
        for _ in range(600):
            z = centres[torch.randint(4, (64,))] + 0.1 * torch.randn(64, 16)
            book(z, torch.ones(64, dtype=torch.bool))
        idx, _, _ = book.eval()(centres, torch.ones(4, dtype=torch.bool))
        used[restart_below] = len(set(idx.tolist()))
    assert used == {0.0: 1, 0.1: 4}


def test_a_pi_without_the_goal_reads_only_the_grid_and_the_skill(batch_data):
    """pi_goal=False (G in p only): another goal changes nothing pi does, as the same skill does; BC refuses it."""
    eps, table = batch_data
    cfg = ModelConfig(**SMALL, pi_goal=False)
    torch.manual_seed(7)
    pi = Policy(cfg).eval()
    b = collate(eps[:2], table)
    k = F.one_hot(torch.randint(0, cfg.K, b["actions"].shape), cfg.K).float()
    with torch.no_grad():
        a = pi(b, k)
        other = pi({**b, "G": torch.randn_like(b["G"])}, k)
        skill = pi(b, F.one_hot((k.argmax(-1) + 1) % cfg.K, cfg.K).float())
    assert torch.equal(a, other) and not torch.allclose(a, skill)
    assert pi.trunk.inp.in_features == 2 * cfg.d_modality
    with pytest.raises(ValueError, match="must read the goal"):
        Policy(cfg, use_skills=False)
