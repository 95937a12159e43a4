"""last-skills: subgoal events, steerability, the look-ahead oracle and the gallery, on real minigrid
environments, minigrid's own bot and a small trained checkpoint."""

import html.parser
import json
import os
import re

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import cli

from last_ros.agent import Checkpoint
from last_ros.envs import Episode
from last_ros.envs.events import EventWatch, event_kind
from last_ros.envs.expert import Expert
from last_ros.tvi.library import q_decoded
from last_ros.evaluate.oracle import Oracle, planning_bot
from last_ros.evaluate.steer import (ReplayMismatch, Rollout, Start, demo_macros, forced_rollouts, horizon_for, nmi,
                                     start_states, summarise)


def _bot_episode(level, seed):
    """The bot's episode: [(action, subgoal, event)] per step."""
    ep = Episode(level)
    ep.reset(seed)
    bot = Expert(ep)
    bot.start()
    watch, out = EventWatch(ep.env), []
    while not ep.last.done:
        action, subgoal = bot.act()
        ep.step(action)
        out.append((action, subgoal, watch.step(action)))
    ep.close()
    return out


def test_events_follow_the_bot_through_put_next_and_open_door():
    steps = _bot_episode("BabyAI-PutNextLocal-v0", 1_000_003)
    events = [e for _, _, e in steps if e]
    picks = [(a, s) for a, s, e in steps if e.startswith("pick up ")]
    drops = [(a, s) for a, s, e in steps if e.startswith("drop ")]
    assert picks == [(3, "Pickup")] and drops == [(4, "Drop")]  # once each, at the bot's own pickup and drop
    assert events.index(next(e for e in events if e.startswith("pick up"))) > 0  # it came to face it first
    assert any(e.startswith("face ") for e in events[:events.index(next(e for e in events if e.startswith("pick")))])
    opened = [(a, e) for a, _, e in _bot_episode("BabyAI-OpenDoor-v0", 1_000_001) if e.startswith("open ")]
    assert len(opened) == 1 and opened[0][0] == 5 and opened[0][1].endswith(" door")  # the toggle that opened it
    assert event_kind("pick up red key") == "pick up key" and event_kind("open grey door") == "open door"
    assert event_kind("") == ""


def test_normalised_mutual_information():
    assert nmi([(0, "a"), (1, "b")] * 5) == pytest.approx(1.0)
    assert nmi([(0, "a"), (0, "b"), (1, "a"), (1, "b")]) == pytest.approx(0.0)
    assert nmi([(0, "a")] * 4) == 0.0
    assert 0 < nmi([(0, "a"), (0, "a"), (0, "b"), (1, "b")]) < 1


def _start(i):
    return Start("BabyAI-GoTo-v0", i, "go to the ball", 0, [], [], np.zeros((1, 7, 7, 3), np.uint8), "test")


def test_the_verdict_says_whether_the_choice_of_skill_commits_the_agent():
    starts = [_start(i) for i in range(20)]
    same = [Rollout(i, k, "face red door" if i % 2 else "", 3) for i in range(20) for k in (1, 2)]
    s = summarise(same, starts, [1, 2], 8)
    assert s["verdict"].startswith("not steerable: every kept skill") and s["nmi_kind"] == 0.0
    assert s["differs_kind"] == 0.0 and s["differs_actions"] == 0.0 and s["differs_pose"] == 0.0
    turns = [Rollout(i, k, "", 2, [k - 1, 2], (3, 3 + k, k, "")) for i in range(20) for k in (1, 2)]
    s = summarise(turns, starts, [1, 2], 8)
    assert s["differs_kind"] == 0.0 and s["differs_actions"] == 1.0 and s["differs_pose"] == 1.0
    apart = [Rollout(i, k, "pick up blue key" if k == 1 else "open red door", 2) for i in range(20) for k in (1, 2)]
    s = summarise(apart, starts, [1, 2], 8)
    assert s["steerable"] and s["nmi_kind"] == pytest.approx(1.0) and s["differs_kind"] == 1.0
    assert [r["dominant"] for r in s["skills"]] == ["pick up key", "open door"] == [r["commonest_event"] for r in s["skills"]]
    # a skill that mostly does nothing is told apart by nothing: the verdict looks at the events it does lead to
    idle = [Rollout(i, k, "face red door" if (k == 1 or i % 3 == 0) else "", 3) for i in range(20) for k in (1, 2)]
    s = summarise(idle, starts, [1, 2], 8)
    assert [r["dominant"] for r in s["skills"]] == ["face door", "none"] and s["verdict"].startswith("not steerable: every")
    assert horizon_for(2.5) == 8 and horizon_for(6) == 12 and horizon_for(6, 5) == 5


@pytest.fixture(scope="module")
def library(checkpoints, segmented):
    ckpt = Checkpoint(checkpoints["last"])
    trajs, decoded, _ = q_decoded(ckpt, [segmented])
    return ckpt, trajs, decoded


def test_forced_skills_continue_the_replayed_demonstration_as_the_batch_pass_would(library):
    ckpt, trajs, decoded = library
    starts, median = start_states(trajs, decoded, 4)
    assert {s.level for s in starts} == {t.provenance.level for t in trajs} and all(s.t == 0 for s in starts[:1])
    assert len(starts) == sum(min(4, sum(1 + sum(a != b for a, b in zip(ks, ks[1:])) for tr, ks in zip(trajs, decoded)
                                           if tr.provenance.level == lv)) for lv in {s.level for s in starts})
    # and halfway through each demonstration, where pi reads a prefix of the demonstration first
    starts += [Start(tr.provenance.level, tr.provenance.seed, tr.goal, len(tr) // 2, tr.actions[:len(tr) // 2].tolist(),
                     ks[:len(tr) // 2], tr.images[:len(tr) // 2 + 1], "test") for tr, ks in zip(trajs, decoded)
               if len(tr) >= 4]
    assert any(s.t >= 2 for s in starts)
    H = 6
    rollouts = forced_rollouts(ckpt, starts, ckpt.kept, H, batch=3, film={1})
    assert len(rollouts) == len(starts) * len(ckpt.kept)
    pi = ckpt.models["pi"]
    for r in rollouts:
        s = starts[r.start]
        assert 1 <= r.steps <= H and (r.event or r.steps == H or len(r.actions) == r.steps)
        assert (r.frames is not None) == (r.start == 1) and (r.frames is None or len(r.frames) == r.steps + 1)
        # Independently: replay the prefix and the rollout's actions, and let pi's batch pass (no cache) read
        # the whole sequence, q's skills then the forced one: its greedy actions are the rollout's.
        env = Episode(s.level)
        views = [env.reset(s.seed)]
        for a in s.actions + r.actions[:-1]:
            views.append(env.step(a))
        env.step(r.actions[-1])
        u = env.env.unwrapped
        assert r.end == (*map(int, u.agent_pos), u.agent_dir, f"{u.carrying.color} {u.carrying.type}" if u.carrying else "")
        env.close()
        ks = torch.tensor(s.skills + [r.skill] * r.steps)
        batch = {"images": torch.from_numpy(np.stack([v.image for v in views])).long()[None],
                 "directions": torch.tensor([v.direction for v in views])[None],
                 "G": ckpt.goals(s.mission)[None], "mask": torch.ones(1, len(views), dtype=torch.bool)}
        beta = torch.zeros(1, len(views), dtype=torch.bool)
        beta[0, 0] = beta[0, s.t] = True
        with torch.no_grad():
            logits = pi(batch, F.one_hot(ks, ckpt.models["pi"].cfg.K).float()[None], beta)
        assert logits[0, s.t:].argmax(-1).tolist() == r.actions


def test_a_demonstration_that_does_not_replay_is_named(library):
    ckpt, trajs, decoded = library
    tr, ks = next((tr, ks) for tr, ks in zip(trajs, decoded) if len(tr) >= 4)
    late = Start(tr.provenance.level, tr.provenance.seed, tr.goal, 3, tr.actions[:3].tolist(), ks[:3], tr.images[:4],
                 f"{tr.provenance.bag} episode {tr.provenance.episode_id}")
    late.actions[0] = (late.actions[0] + 1) % 3  # another turn or step: the recorded view cannot come back
    with pytest.raises(ReplayMismatch, match=re.escape(late.source) + f".*seed {late.seed}"):
        forced_rollouts(ckpt, [late], ckpt.kept[:1], 4)


def test_a_bot_built_mid_episode_plans_only_what_is_left_and_finishes():
    level, seed = "BabyAI-GoToSeq-v0", 1_000_011  # "go to the grey box and go to the red ball, then go to the yellow key"
    ep = Episode(level)
    ep.reset(seed)
    expert = Expert(ep)
    expert.start()
    instrs = ep.env.unwrapped.instrs
    assert hasattr(instrs, "a_done")
    full = len(expert.bot.stack)
    while instrs.a_done != "success" and instrs.b_done != "success":
        ep.step(expert.act()[0])
    seen = expert.bot.vis_mask.copy()
    bot = planning_bot(ep.env, seen)
    assert 0 < len(bot.stack) < full  # the clause done is not planned again
    for _ in range(300):
        step = ep.step(int(bot.replan()))
        if step.done:
            break
    assert step.terminated and step.reward > 0
    ep.close()


def test_an_oracle_episode_plays_kept_skills_and_counts_its_decisions(checkpoints):
    ckpt = Checkpoint(checkpoints["last"])
    oracle = Oracle(ckpt, horizon=6, max_steps=40)
    ep = oracle.episode("BabyAI-GoToLocal-v0", 7)
    assert 1 <= ep.steps <= 40 and len(ep.skills) == ep.steps and set(ep.skills) <= set(ckpt.kept)
    assert ep.decisions >= 1 and ep.decisions == ep.completed + ep.ranked + ep.blind
    assert ep.success != ep.truncated
    again = Oracle(ckpt, horizon=6, max_steps=40).episode("BabyAI-GoToLocal-v0", 7)
    assert again == ep  # deterministic


def test_the_oracle_over_fixed_macros_plays_each_one_blind_from_its_decision(library):
    ckpt, trajs, decoded = library
    H = 6
    macros = demo_macros(trajs, decoded, 6, H)
    pieces = []  # q's segments, independently: where its skill changes
    for tr, ks in zip(trajs, decoded):
        cuts = [0] + [i for i in range(1, len(ks)) if ks[i] != ks[i - 1]] + [len(ks)]
        pieces += [tuple(tr.actions[a:min(b, a + H)].tolist()) for a, b in zip(cuts, cuts[1:])]
    moves = [w for w in set(pieces) if w not in {(3,), (4,), (5,)}]
    assert macros[:3] == [(3,), (4,), (5,)] and len(macros) == 6 and all(1 <= len(m) <= H for m in macros)
    assert [pieces.count(m) for m in macros[3:]] == sorted((pieces.count(w) for w in moves), reverse=True)[:3]
    assert len(demo_macros(trajs, decoded, 2, H)) == 4  # a pick-up, a drop, a toggle and one move at least
    oracle = Oracle(ckpt, H, 40, macros)
    ep = next(e for e in map(lambda seed: oracle.episode("BabyAI-GoToLocal-v0", seed), range(20)) if e.decisions >= 3)
    assert set(ep.skills) <= set(range(6)) and len(ep.actions) == ep.steps
    assert Oracle(ckpt, H, 40, macros).episode("BabyAI-GoToLocal-v0", ep.seed) == ep
    # Independently: replay its actions; a decision falls at the start, at the end of the macro in force or
    # after an event, and from each one the macro chosen is played as it stands
    env = Episode("BabyAI-GoToLocal-v0")
    env.reset(ep.seed)
    watch, due, decided = EventWatch(env.env), True, 0
    for t, (a, k) in enumerate(zip(ep.actions, ep.skills)):
        if due:
            begun, decided = t, decided + 1
        assert a == macros[k][t - begun]
        env.step(a)
        due = bool(watch.step(a)) or t + 1 - begun >= len(macros[k])
    env.close()
    assert decided == ep.decisions


def test_a_choice_that_changes_nothing_is_not_taken_while_another_can_be(checkpoints):
    """Over macros with a drop among them, the oracle chose the empty-handed drop (which changes nothing) as
    soon as every move left the bot a longer path, and then again at every step: 36-38 of 40 steps on two
    of these eight GoToLocal episodes, both lost. pi plays no part here: the macros are the whole agent."""
    oracle = Oracle(Checkpoint(checkpoints["last"]), 6, 40, [(4,), (2, 2), (0, 2), (1, 2)])
    episodes = [oracle.episode("BabyAI-GoToLocal-v0", seed) for seed in range(8)]
    assert [ep.actions.count(4) for ep in episodes] == [0] * 8  # nothing is ever carried on GoToLocal
    assert all(ep.success for ep in episodes) and sum(ep.still for ep in episodes) == 0


class _Images(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.src, self.tags = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.src.append(dict(attrs)["src"])


@pytest.mark.slow
def test_last_skills_writes_the_measures_the_oracle_table_and_a_gallery_whose_images_decode(checkpoints, segmented,
                                                                                             tmp_path):
    from PIL import Image

    out = tmp_path / "skills"
    run = cli("last-skills", checkpoints["last"], "--demos", segmented, "--out", out, "--starts", "3", "--oracle",
              "--levels", "BabyAI-GoToLocal-v0", "--episodes", "2", "--workers", "1", "--max-steps", "30",
              "--baseline", checkpoints["bc"], "--no-progress", check=True)
    assert "steerability  " in run.stdout and "oracle" in run.stdout
    steer = json.loads((out / "steer.json").read_text())
    assert steer["starts"] == 6 and steer["rollouts"] == 6 * len(Checkpoint(checkpoints["last"]).kept)
    assert (out / "skill_events.png").stat().st_size > 0
    page = _Images()
    page.feed((out / "gallery" / "index.html").read_text())
    assert page.tags[0] == "html" and page.src
    for src in page.src:
        with Image.open(out / "gallery" / src) as im:
            assert im.format == "GIF" and im.n_frames >= 2
    rows = (out / "oracle" / "table.md").read_text()
    assert "last oracle" in rows and "last p" in rows and "bc" in rows
    assert "paired" in (out / "oracle" / "paired.md").read_text()
    # a stopped run: its last episode's line cut off; --resume plays that one again and gives the same figures
    partial = out / "oracle" / "partial.jsonl"
    lines = partial.read_text().splitlines()
    assert len(lines) == 1 + 2
    partial.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:20])
    again = [*run.args[1:], "--resume"]
    assert cli("last-skills", *again, check=True).stdout.split("written")[0] == run.stdout.split("written")[0]
    assert (out / "oracle" / "episodes.jsonl").read_text().count("oracle") == 2
    refused = cli("last-skills", *run.args[1:])
    assert refused.returncode == 2 and "--resume" in refused.stderr
    before = {f: f.stat().st_mtime_ns for f in out.rglob("*") if f.is_file()}
    other = cli("last-skills", *again, "--horizon", "5")
    assert other.returncode == 2 and "horizon" in other.stderr and "another --out" in other.stderr
    assert {f: f.stat().st_mtime_ns for f in out.rglob("*") if f.is_file()} == before  # refused before writing


def test_last_skills_refuses_what_it_cannot_measure(checkpoints, segmented, tmp_path):
    run = cli("last-skills", checkpoints["last"], "--out", tmp_path / "a")
    assert run.returncode == 2 and "--demos" in run.stderr
    run = cli("last-skills", checkpoints["last"], "--demos", tmp_path / "nothing", "--out", tmp_path / "a")
    assert run.returncode == 2 and "nothing: no such folder" in run.stderr
    run = cli("last-skills", checkpoints["last"], "--demos", segmented, "--oracle", "--levels", "BabyAI-GoToLocl-v0",
              "--out", tmp_path / "a")
    assert run.returncode == 2 and "GoToLocl" in run.stderr
    run = cli("last-skills", checkpoints["last"], "--demos", segmented, "--macros", "--out", tmp_path / "a")
    assert run.returncode == 2 and "give --oracle too" in run.stderr
    run = cli("last-skills", checkpoints["bc"], "--demos", segmented, "--out", tmp_path / "b", "--no-progress")
    assert run.returncode == 2 and "no kept skills" in run.stderr
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "x").write_text("")
    run = cli("last-skills", checkpoints["last"], "--demos", segmented, "--out", tmp_path / "c")
    assert run.returncode == 2 and "not empty" in run.stderr


@pytest.mark.slow
def test_the_oracle_workers_go_when_last_skills_is_killed(checkpoints, segmented, tmp_path):
    """A killed last-skills left its worker processes playing oracle episodes on, with ppid 1."""
    import signal
    import subprocess

    from conftest import wait_for

    proc = subprocess.Popen(["last-skills", str(checkpoints["last"]), "--demos", str(segmented), "--starts", "2",
                             "--oracle", "--levels", "BabyAI-GoToLocal-v0", "--episodes", "100", "--workers", "2",
                             "--no-gallery", "--no-progress", "--out", str(tmp_path / "skills")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def workers():
        found = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        return [pid for pid in found if "spawn_main" in open(f"/proc/{pid}/cmdline").read()]

    try:
        wait_for(lambda: len(workers()) == 2, 120, "the oracle's two workers")
        running = workers()
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        wait_for(lambda: not any(os.path.exists(f"/proc/{pid}") for pid in running), 15, "the workers to go")
    finally:
        if proc.poll() is None:
            proc.kill()
