"""The test-time hierarchy (ROS-free): Eq. 4 online, kept skills, seeded sampling, checkpoint errors,
in-process evaluation, and p trained to hold a skill where the LLM put no boundary."""

import pytest
import torch

from conftest import EVAL_LEVEL
from last_ros.agent import Checkpoint, HighLevel
from last_ros.envs.levels import eval_seeds
from last_ros.evaluate import run_in_process
from last_ros.evaluate.rollout import run_levels
from last_ros.nodes.lockstep import AHEAD, CURRENT, NEW, SKIPPED, STALE, UNSEEN, Lockstep
from last_ros.models.checkpoint import CheckpointError


def test_lockstep_names_every_kind_of_message():
    order = Lockstep()
    assert order.where(4, 0) == NEW and order.where(4, 3) == UNSEEN
    order.begin(4)
    assert order.where(4, 0) == CURRENT
    order.answered()
    assert (order.where(4, 0), order.where(4, 1), order.where(4, 2)) == (STALE, CURRENT, AHEAD)
    assert order.where(5, 0) == NEW and order.where(5, 2) == UNSEEN
    # step 0 of an older episode of the same run is late or forged, not a new episode: it must not reset
    # the nodes in the middle of episode 4
    assert order.where(0, 0) == STALE and order.where(3, 0) == STALE
    # nor is step 0 of one past the next: a forged episode 999 must not make the run's real episodes stale
    assert order.where(999, 0) == SKIPPED and order.where(6, 0) == SKIPPED and order.where(5, 0) == NEW
    order.forget()  # deactivated, the node may have missed episodes: the next one it sees begins
    assert order.where(9, 0) == NEW
    order.begin(4)
    order.answered()
    # another run's episodes begin afresh at their step 0, whatever their numbers
    assert order.where(0, 0, "other") == NEW and order.where(4, 1, "other") == UNSEEN
    order.begin(0, "other")
    assert order.where(0, 0, "other") == CURRENT and order.where(4, 1) == UNSEEN


@pytest.mark.slow
def test_episodes_hold_a_kept_skill_until_p_ends_it(checkpoints):
    ckpt = Checkpoint(checkpoints["last"])
    assert ckpt.kept and set(ckpt.kept) < set(range(ckpt.config.K))
    results = run_in_process(ckpt, EVAL_LEVEL, eval_seeds(EVAL_LEVEL, 6), batch=4)
    assert [r.seed for r in results] == list(eval_seeds(EVAL_LEVEL, 6))
    for r in results:
        assert len(r.actions) == len(r.skills) == len(r.betas) == r.steps > 0
        assert r.betas[0] == 1  # beta_1 = 1
        assert set(r.skills) <= set(ckpt.kept)  # only kept skills (Sec. 4.3)
        for t in range(1, r.steps):
            assert r.betas[t] or r.skills[t] == r.skills[t - 1], (r.seed, t)  # k held until beta_t = 1
    assert any(r.success for r in results)  # trained on this level: it solves some


@pytest.mark.slow
def test_batched_episodes_equal_one_at_a_time(checkpoints):
    ckpt = Checkpoint(checkpoints["last"])
    seeds = eval_seeds(EVAL_LEVEL, 5)
    batched = run_in_process(ckpt, EVAL_LEVEL, seeds, batch=3)
    alone = [run_in_process(ckpt, EVAL_LEVEL, [s], batch=1)[0] for s in seeds]
    assert [(r.actions, r.skills, r.betas) for r in batched] == [(r.actions, r.skills, r.betas) for r in alone]


@pytest.mark.slow
def test_sampling_is_seeded_per_episode(checkpoints):
    ckpt = Checkpoint(checkpoints["last"])
    seeds = list(eval_seeds(EVAL_LEVEL, 4))
    a = run_in_process(ckpt, EVAL_LEVEL, seeds, batch=4, greedy=False)
    b = run_in_process(ckpt, EVAL_LEVEL, seeds[::-1], batch=2, greedy=False)[::-1]  # other slots, other order
    assert [(r.actions, r.skills) for r in a] == [(r.actions, r.skills) for r in b]
    greedy = run_in_process(ckpt, EVAL_LEVEL, seeds, batch=4)
    assert [r.actions for r in a] != [r.actions for r in greedy]


@pytest.mark.slow
def test_bc_acts_without_skills(checkpoints):
    ckpt = Checkpoint(checkpoints["bc"])
    assert ckpt.high_level() is None
    (r,) = run_in_process(ckpt, EVAL_LEVEL, [7])
    assert r.steps and not r.skills and not r.betas


@pytest.mark.slow
def test_without_kept_skills_every_skill_is_allowed(checkpoints):
    """Without kept skills (a checkpoint saved mid-training) every skill is allowed."""
    ckpt = Checkpoint(checkpoints["last"])
    high = HighLevel(ckpt.models["p"], kept=None)
    assert bool(high.allowed.all())


@pytest.mark.slow
def test_missing_corrupt_and_incompatible_checkpoints_name_the_file(tmp_path, checkpoints):
    with pytest.raises(CheckpointError, match=f"{tmp_path / 'none.pt'}: no such checkpoint"):
        Checkpoint(tmp_path / "none.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(CheckpointError, match=f"{bad}: not a loadable checkpoint"):
        Checkpoint(bad)
    state = torch.load(checkpoints["last"], weights_only=True)
    del state["digest"]  # the files below stand for other versions' and tools', which write none
    old = tmp_path / "old.pt"
    torch.save({**state, "format": "last_ros.tvi/1"}, old)
    with pytest.raises(CheckpointError, match=f"{old}: made by another version of last_ros"):
        Checkpoint(old)
    shrunk = tmp_path / "shrunk.pt"
    torch.save({**state, "models": {k: v for k, v in state["models"].items() if "pi." not in k}}, shrunk)
    with pytest.raises(CheckpointError, match=f"{shrunk}: incompatible checkpoint"):
        Checkpoint(shrunk)


def test_p_is_taught_to_hold_a_skill_where_the_llm_put_no_boundary():
    """Eq. 4 gives q~(beta_t = 0) = 1 where beta_bar_t = 0; kl_beta scores p there with -log p(beta_t = 0)."""
    from last_ros.tvi.objective import categorical_kl, kl_beta

    q = torch.randn(1, 4, 2)
    p = torch.randn(1, 4, 2, requires_grad=True)
    beta_bar = torch.tensor([[1, 0, 1, 0]])
    mask = torch.ones(1, 4, dtype=torch.bool)
    got = kl_beta(q, p, beta_bar, mask)
    want = -p.log_softmax(-1)[0, 1, 0] + categorical_kl(q[0, 2], p[0, 2]) - p.log_softmax(-1)[0, 3, 0]
    assert torch.allclose(got, want)
    got.backward()
    assert p.grad[0, 1].abs().sum() > 0 and p.grad[0, 0].abs().sum() == 0  # t = 1 is beta_1 = 1 for both


@pytest.mark.slow
def test_skill_probes_replace_p_s_ids_and_keep_the_rest(checkpoints):
    ckpt = Checkpoint(checkpoints["last"])
    ckpt.kept = list(range(ckpt.config.K))  # this small run keeps one skill: nothing to shuffle; keep all
    seeds = list(eval_seeds(EVAL_LEVEL, 6))
    run = lambda skills, s=seeds: run_in_process(ckpt, EVAL_LEVEL, s, batch=3, skills=skills)  # noqa: E731
    k = ckpt.kept[-1]
    for r in run(f"fixed:{k}"):  # one kept skill for the whole episode, p's beta ignored
        assert set(r.skills) == {k} and r.betas == [1] + [0] * (r.steps - 1)
    for probe in ("random", "shuffled"):
        results = run(probe)
        assert results == run(probe, seeds[::-1])[::-1]  # drawn per episode: any slot, any order
        for r in results:
            assert set(r.skills) <= set(ckpt.kept) and r.betas[0] == 1
            for t in range(1, r.steps):
                assert r.betas[t] or r.skills[t] == r.skills[t - 1], (probe, r.seed, t)
    # At the first step p sees the same inputs probed or not, so "shuffled" gives its choice's image under
    # the episode's permutation: for these seeds, not always the choice itself
    firsts = [(theirs.skills[0], mine.skills[0]) for mine, theirs in zip(run("shuffled"), run("p"))]
    assert any(a != b for a, b in firsts), firsts
    assert len({r.skills[0] for r in run("random")}) > 1  # random draws differ between episodes
    with pytest.raises(ValueError, match="one of the kept skills"):
        run(f"fixed:{ckpt.config.K}")
    with pytest.raises(ValueError, match="expected p, fixed:K"):
        run("sometimes")


def test_skills_that_last_are_held_at_least_their_minimum(checkpoints):
    """min_steps: p's beta_t = 1 is ignored until the skill in force has run that long; the first step still
    chooses, and with a minimum of 1 the episodes are p's own."""
    ckpt = Checkpoint(checkpoints["last"])
    seeds = eval_seeds(EVAL_LEVEL, 6)
    own = run_in_process(ckpt, EVAL_LEVEL, seeds, batch=3)
    assert [r.row() for r in run_in_process(ckpt, EVAL_LEVEL, seeds, batch=3, min_steps=1)] == [r.row() for r in own]
    lasting = run_in_process(ckpt, EVAL_LEVEL, seeds, batch=3, min_steps=4)
    for r in lasting:
        starts = [t for t, b in enumerate(r.betas) if b]
        assert starts[0] == 0 and all(b - a >= 4 for a, b in zip(starts, starts[1:])), (r.seed, starts)
    assert sum(r.switches for r in lasting) <= sum(r.switches for r in own)


class _Runs:
    def __reduce__(self):  # unpickling it would run a shell command
        import os

        return (os.system, ("touch pwned",))


@pytest.mark.parametrize("payload", ["a blocked module's function", "a function"])
def test_a_file_that_would_run_code_is_refused_in_our_words_whatever_torch_says(tmp_path, payload, monkeypatch):
    """torch words its refusals differently ("Unsupported global" for a function it does not allow, "unsupported
    GLOBAL ... whose module posix is blocked" for os.system); each is the same refusal, and torch's advice to
    load it anyway is never passed on."""
    monkeypatch.chdir(tmp_path)
    evil = tmp_path / "evil.pt"
    torch.save({"format": "x", "a": _Runs() if payload.startswith("a blocked") else print}, evil)
    with pytest.raises(CheckpointError) as err:
        Checkpoint(evil)
    assert str(err.value) == f"{evil}: not a last_ros checkpoint: it holds Python objects besides tensors and plain " \
        "data, and will not be loaded (that could run code)"
    assert not (tmp_path / "pwned").exists()


def test_bytes_flipped_inside_a_checkpoint_are_found_at_load(checkpoints, tmp_path):
    """64 bytes flipped mid-file loaded as other weights (a vocabulary value of 3.9e37), and the nodes ran
    with them: torch checks no checksum, the digest saved with the state does."""
    import zipfile

    good = checkpoints["last"]
    data = bytearray(good.read_bytes())
    with zipfile.ZipFile(good) as z:  # the middle of the largest tensor's bytes, wherever the archive put it
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
        start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    at = start + info.file_size // 2
    data[at:at + 64] = bytes(b ^ 0xFF for b in data[at:at + 64])
    bad = tmp_path / "flipped.pt"
    bad.write_bytes(bytes(data))
    assert torch.load(bad, weights_only=True)["format"]  # torch itself loads it
    with pytest.raises(CheckpointError, match=f"{bad}: damaged: its contents differ from the digest"):
        Checkpoint(bad)
    assert Checkpoint(good).kept is not None  # the file it came from loads


def test_levels_in_one_batch_play_the_episodes_each_level_plays_alone():
    """last-eval's in-process loop (run_levels: the levels' episodes share one batch of environments, the
    longest step limit first) plays every episode as each level on its own does, returned in the order
    given; a slot that moves from one level to another keeps nothing of the last."""
    ckpt = Checkpoint("pretrained/last.pt")
    seeds = {"BabyAI-GoToLocal-v0": eval_seeds("BabyAI-GoToLocal-v0", 5),  # 64 steps at most: played second
             "BabyAI-MiniBossLevel-v0": eval_seeds("BabyAI-MiniBossLevel-v0", 4)}  # 100
    together = run_levels(ckpt, seeds, batch=3)
    alone = [r for lv, ss in seeds.items() for r in run_in_process(ckpt, lv, ss, batch=3)]
    assert [(r.level, r.seed) for r in together] == [(lv, s) for lv, ss in seeds.items() for s in ss]
    assert [(r.success, r.steps, r.actions, r.skills, r.betas) for r in together] == \
        [(r.success, r.steps, r.actions, r.skills, r.betas) for r in alone]
    assert len({r.steps for r in together}) > 2  # episodes of different lengths: slots change level mid-run
