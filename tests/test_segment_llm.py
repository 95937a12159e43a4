"""The llm backend against a real chat-completions server on loopback:
parsing, validation, the retry with the error stated, the fallback, retries
on 429 and 5xx, the concurrency limit, the cache, and the API key's privacy."""

import json
import subprocess
from pathlib import Path

import pytest

from conftest import cli
from chat_server import ChatServer, actions_in, is_retry, segment_like_an_llm
from last_ros.data import load_trajectories
from last_ros.segment import LLMConfig, Segmenter, check, rules


def run(server, trajs, tmp_path, **config):
    cfg = LLMConfig(**{"base_url": server.base_url, "model": "stand-in", "cache_dir": tmp_path / "cache",
                       "backoff_s": 0.01, "max_retries": 2, **config})
    seg = Segmenter("llm", cfg)
    return seg, {t.key: r for t, r in seg.segment_all(trajs)}


def test_well_formed_replies_python_and_json(demos, tmp_path):
    with ChatServer(lambda req, n: (200, segment_like_an_llm(req, python=n % 2 == 0), None)) as server:
        seg, results = run(server, demos, tmp_path)
    assert len(server.requests) == len(demos)
    for t in demos:
        r = results[t.key]
        assert not r.fallback and r.failures == []
        check(r.pieces, t.actions)
        assert r.pieces[0].description == f"{t.goal}, part 1"
    assert server.requests[0]["model"] == "stand-in" and server.requests[0]["messages"][0]["role"] == "system"


def test_malformed_reply_is_retried_with_the_error_stated(demos, tmp_path):
    def script(req, n):
        if is_retry(req):
            return 200, segment_like_an_llm(req), None
        return 200, "{go to the ball: [turn left, move forward]}", None  # the paper's unquoted style

    with ChatServer(script) as server:
        _, results = run(server, demos[:2], tmp_path)
    assert len(server.requests) == 4
    retry = next(r for r in server.requests if is_retry(r))
    assert retry["messages"][-2] == {"role": "assistant", "content": "{go to the ball: [turn left, move forward]}"}
    assert "quote" in retry["messages"][-1]["content"]
    for r in results.values():
        assert r.failures == ["not a dict"] and not r.fallback


def test_wrong_actions_fall_back_to_rules_and_are_marked(demos, tmp_path):
    def script(req, n):
        words = actions_in(req)
        words[0] = "turn right" if words[0] != "turn right" else "turn left"  # one action wrong
        return 200, repr({f"part {i}": words[i:i + 3] for i in range(0, len(words), 3)}), None

    with ChatServer(script) as server:
        _, results = run(server, demos[:3], tmp_path)
    assert len(server.requests) == 6  # one answer and one retry each
    retry = next(r for r in server.requests if is_retry(r))
    assert "do not reproduce the demonstration" in retry["messages"][-1]["content"]
    for t in demos[:3]:
        r = results[t.key]
        assert r.fallback and r.failures == ["actions differ", "actions differ"]
        assert r.pieces == rules.segment(t.goal, t.actions)


def test_a_piece_of_seven_actions_is_refused(demos, tmp_path):
    long = max(demos, key=len)
    assert len(long) >= 7

    def script(req, n):
        words = actions_in(req)
        return 200, repr({"first seven": words[:7], "rest": words[7:]} if len(words) > 7 else {"all": words}), None

    with ChatServer(script) as server:
        _, results = run(server, [long], tmp_path)
    r = results[long.key]
    assert r.fallback and r.failures == ["segment length", "segment length"]
    retry = next(r for r in server.requests if is_retry(r))
    assert "has 7 actions; each segment must have 1 to 5" in retry["messages"][-1]["content"]


def test_429_then_success_is_retried_honouring_retry_after(demos, tmp_path):
    def script(req, n):
        return (429, "slow down", {"Retry-After": "0"}) if n == 1 else (200, segment_like_an_llm(req), None)

    with ChatServer(script) as server:
        seg, results = run(server, demos[:1], tmp_path)
    assert len(server.requests) == 2 and seg.client.stats.retries == 1
    assert not results[demos[0].key].fallback


def test_500_forever_gives_up_and_falls_back(demos, tmp_path):
    with ChatServer(lambda req, n: (500, "internal error", None)) as server:
        seg, results = run(server, demos[:1], tmp_path)
    assert len(server.requests) == 3  # max_retries=2
    r = results[demos[0].key]
    assert r.fallback and r.failures == ["http 500"]
    assert r.pieces == rules.segment(demos[0].goal, demos[0].actions)
    assert not any((tmp_path / "cache").rglob("*.json"))  # failures are not cached


def test_concurrency_limit_holds(demos, tmp_path):
    many = demos * 3
    with ChatServer(lambda req, n: (200, segment_like_an_llm(req), None), delay_s=0.15) as server:
        _, _ = run(server, many, tmp_path, concurrency=3)
    assert server.max_in_flight == 3


def test_second_run_sends_no_request_and_the_key_stays_private(demos, tmp_path, monkeypatch):
    monkeypatch.setenv("LAST_ROS_TEST_KEY", "sk-test-very-secret")
    with ChatServer(lambda req, n: (200, segment_like_an_llm(req), None)) as server:
        _, first = run(server, demos, tmp_path, api_key_env="LAST_ROS_TEST_KEY")
        sent = len(server.requests)
        seg, second = run(server, demos, tmp_path, api_key_env="LAST_ROS_TEST_KEY")
    assert sent == len(demos) and len(server.requests) == sent  # nothing sent the second time
    assert seg.client.stats.cache_hits == len(demos) and seg.client.stats.requests == 0
    assert first == second
    assert server.headers[0]["Authorization"] == "Bearer sk-test-very-secret"
    for f in (tmp_path / "cache").rglob("*"):
        if f.is_file():
            assert "sk-test-very-secret" not in f.read_text()
    assert "sk-test" not in json.dumps(seg.settings)


def test_last_segment_cli_with_an_llm_endpoint(demo_bag, tmp_path):
    import shutil

    bag = tmp_path / "bag"
    shutil.copytree(demo_bag, bag)
    with ChatServer(lambda req, n: (200, segment_like_an_llm(req), None)) as server:
        cmd = ["last-segment", str(bag), "--backend", "llm", "--base-url", server.base_url, "--model", "stand-in",
               "--cache", str(tmp_path / "cache"), "--no-progress"]
        r = cli(*cmd)
        assert r.returncode == 0, r.stderr
        assert "6 requests (0 retries), 0 cache hits" in r.stdout
        assert "fallbacks to rules: 0" in r.stdout
        trajs = load_trajectories(bag, segmentation="llm")
        assert all(t.g[0].endswith("part 1") and t.beta_bar[0] and t.segmentation == "llm" for t in trajs)
        again = cli(*cmd)
        assert again.returncode == 0 and "6 episode(s) were already done" in again.stdout
        other = cli(*cmd[:-1], "--model", "another", "--no-progress")
        assert other.returncode == 2 and "other settings" in other.stderr and "'stand-in' there" in other.stderr
        assert len(server.requests) == 6


# -- a hostile endpoint cannot crash, hang or steal ---------------------------------

@pytest.mark.parametrize("reply", ["{**{'a': ['turn left']}}", None, 7, "[" * 100_000 + "]" * 100_000],
                         ids=["dict unpacking", "null content", "a number", "100,000 brackets"])
def test_replies_that_crashed_the_run_are_failures_that_fall_back(demos, tmp_path, reply):
    with ChatServer(lambda req, n: (200, reply, None)) as server:
        for _ in range(2):  # and again, from whatever the first run cached
            _, results = run(server, demos[:1], tmp_path)
            r = results[demos[0].key]
            assert r.fallback and r.failures and r.pieces == rules.segment(demos[0].goal, demos[0].actions)


def test_a_huge_reply_and_a_trickled_one_end_in_bounded_time(demos, tmp_path):
    import time

    many = "{" + ",".join(f'"piece {i}": ["turn left"]' for i in range(60_000)) + "}"  # 1.5 MB, many keys
    with ChatServer(lambda req, n: (200, many, None)) as server:
        t0 = time.monotonic()
        _, results = run(server, demos[:1], tmp_path, max_retries=0)
        assert time.monotonic() - t0 < 10
    assert results[demos[0].key].fallback and results[demos[0].key].failures == ["reply too large"]
    with ChatServer(lambda req, n: (200, segment_like_an_llm(req), None), trickle_s=0.2) as server:
        t0 = time.monotonic()
        _, results = run(server, demos[:1], tmp_path / "b", timeout_s=1.0, max_retries=0)
        took = time.monotonic() - t0
    assert results[demos[0].key].fallback and results[demos[0].key].failures == ["timeout or connection"]
    assert took < 4  # the whole request's deadline (1 s), not a per-read timeout that a trickle renews
    # headers at a byte a second: httpx's read timeout never fires before the body; the deadline does
    with ChatServer(lambda req, n: (200, segment_like_an_llm(req), None), trickle_s=1.0, trickle_headers=True) as s:
        t0 = time.monotonic()
        client, results = run(s, demos[:1], tmp_path / "c", timeout_s=1.0, max_retries=1)
        took = time.monotonic() - t0
    assert results[demos[0].key].failures == ["timeout or connection"] and took < 5, took
    assert client.client.stats.requests == 2  # each attempt cut at its deadline, then given up


def test_a_redirect_never_carries_the_key_elsewhere(demos, tmp_path, monkeypatch):
    monkeypatch.setenv("LAST_ROS_TEST_KEY", "sk-test-very-secret")
    with ChatServer(lambda req, n: (200, segment_like_an_llm(req), None)) as elsewhere:
        to = elsewhere.base_url + "/chat/completions"
        with ChatServer(lambda req, n: (302, "moved", {"Location": to})) as server:
            _, results = run(server, demos[:1], tmp_path, api_key_env="LAST_ROS_TEST_KEY")
    assert elsewhere.requests == [] and elsewhere.headers == []
    assert results[demos[0].key].fallback and results[demos[0].key].failures == ["redirect"]


def _tgkill(pid: int, tid: int, sig: int) -> None:
    """A signal to one thread of another process (Linux tgkill): where a Ctrl-C can land."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    assert libc.syscall(234, pid, tid, sig) == 0, ctypes.get_errno()  # 234: SYS_tgkill on x86-64


@pytest.mark.parametrize("to", ["process", "worker threads"])
def test_ctrl_c_stops_a_run_at_once_and_sends_nothing_new(demo_bag, tmp_path, to):
    """Ctrl-C ends the run within seconds whichever thread the kernel hands the signal to."""
    import shutil
    import signal
    import time

    from conftest import wait_for

    bag = tmp_path / "bag"
    shutil.copytree(demo_bag, bag)
    with ChatServer(lambda req, n: (200, segment_like_an_llm(req), None), delay_s=30) as server:
        proc = subprocess.Popen(["last-segment", str(bag), "--backend", "llm", "--base-url", server.base_url,
                                 "--concurrency", "2", "--no-cache", "--no-progress"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        wait_for(lambda: server.in_flight == 2, 60, "two requests in flight")
        t0 = time.monotonic()
        if to == "process":
            proc.send_signal(signal.SIGINT)
        else:
            for tid in [int(t.name) for t in Path(f"/proc/{proc.pid}/task").iterdir()]:
                if tid != proc.pid:
                    _tgkill(proc.pid, tid, signal.SIGINT)
        proc.wait(10)
        took = time.monotonic() - t0
        sent = len(server.requests)
    assert proc.returncode == 130 and took < 3 and sent == 2, (proc.returncode, took, sent)
    assert "interrupted" in proc.stderr.read()


def test_fallbacks_are_asked_again_by_a_later_run(demo_bag, tmp_path):
    import shutil

    bag = tmp_path / "bag"
    shutil.copytree(demo_bag, bag)
    base = ["last-segment", str(bag), "--backend", "llm", "--cache", str(tmp_path / "cache"), "--max-retries", "0",
            "--no-progress"]
    down = [True]  # one endpoint (the settings name it), down for the first run, up after
    with ChatServer(lambda req, n: (500, "down", None) if down[0] else (200, segment_like_an_llm(req), None)) as server:
        base += ["--base-url", server.base_url]
        r = cli(*base)  # a dead endpoint is no success: it fails, keeping what it stored
        assert r.returncode == 1 and "fallbacks to rules: 6" in r.stdout
        assert "6 of 6 episodes fell back to rules, more than --max-fallbacks 0.1: 'llm' is not the LLM's" in r.stderr
        # nor does it pass for the LLM's at training
        t = cli("last-train", bag, "--segmentation", "llm", "--out", tmp_path / "t", "--epochs", "1", "--no-progress")
        assert t.returncode == 2 and "segmentation 'llm': 6 of 6 episodes fell back to rules" in t.stderr, t.stderr
        assert not (tmp_path / "t" / "checkpoint.pt").exists()
        down[0], failed = False, len(server.requests)
        kept = cli(*base, "--keep-fallbacks", "--max-fallbacks", "1")
        assert kept.returncode == 0 and len(server.requests) == failed and "fallbacks to rules: 6" in kept.stdout
        again = cli(*base)
        assert again.returncode == 0, again.stderr
        assert len(server.requests) == failed + 6 and "6 earlier fallback(s) asked again" in again.stdout
        assert "fallbacks to rules: 0" in again.stdout
    assert all(t.segmentation == "llm" for t in load_trajectories(bag, segmentation="llm"))


def test_flags_are_checked_before_any_request_and_the_cache_is_bounded(demo_bag, demos, tmp_path):
    for flags, says in [(["--timeout", "-1"], "--timeout -1"), (["--base-url", "localhost:8000/v1"], "--base-url")]:
        r = cli("last-segment", str(demo_bag), "--backend", "llm", *flags)
        assert r.returncode == 2 and says in r.stderr, r.stderr
    with ChatServer(lambda req, n: (200, segment_like_an_llm(req) + " " * 60_000, None)) as server:
        run(server, demos, tmp_path, cache_max_mb=0.2)  # six replies of about 60 kB
    total = sum(f.stat().st_size for f in (tmp_path / "cache").rglob("*.json"))
    assert 0 < total <= 200_000


def test_a_dead_endpoint_stops_the_run_at_once_and_stores_nothing(demo_bag, tmp_path):
    """A refused connection took 125 s to fail (240 requests of retries, progress only `fallbacks=N`) and still
    stored an `llm` segmentation of the rules' pieces beside the bags (issue 40, point 2)."""
    import shutil
    import socket
    import time

    from last_ros.data import find_bags
    from last_ros.segment.store import path_for

    bag = tmp_path / "bag"
    shutil.copytree(demo_bag, bag)
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    r = cli("last-segment", str(bag), "--backend", "llm", "--base-url", f"http://127.0.0.1:{port}/v1", "--model",
            "stand-in", "--cache", str(tmp_path / "cache"), "--no-progress")
    took = time.monotonic() - t0
    assert r.returncode == 1 and took < 20, (r.returncode, took, r.stderr[-2000:])
    assert f"http://127.0.0.1:{port}/v1" in r.stderr and "cannot connect" in r.stderr, r.stderr[-2000:]
    assert "nothing the LLM did not produce is stored under 'llm'" in r.stderr
    (mcap,) = find_bags(bag)
    assert not path_for(mcap, "llm").exists()


def test_an_endpoint_that_never_answers_stops_the_run_after_episodes_in_a_row(demos, tmp_path):
    from last_ros.segment.llm import LLMUnreachable
    from last_ros.segment.segmenter import NO_REPLY_IN_A_ROW

    with ChatServer(lambda req, n: (503, "overloaded", None)) as server:
        with pytest.raises(LLMUnreachable, match=rf"no reply to {NO_REPLY_IN_A_ROW} episodes in a row"):
            run(server, demos * 3, tmp_path, max_retries=0, concurrency=1)
    assert len(server.requests) == NO_REPLY_IN_A_ROW  # one episode after another, then no more
