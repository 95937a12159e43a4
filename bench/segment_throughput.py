"""Segmentation throughput: episodes per second through `Segmenter.segment_all`, rules and LLM backends.

Method. Trajectories are read once from recorded bags with `load_trajectories`
(not timed); then only the consumption of `Segmenter(...).segment_all(trajs)`
is timed, the Segmenter (and for the LLM its client) being built beforehand.

  rules       the offline backend over every trajectory in the bags; 5 passes
              (--rules-repeats), the median pass gives episodes/s and actions/s.
  llm         the first N trajectories (--llm-episodes, default 32; fewer if
              the bags hold fewer) against tests/chat_server.py, a real HTTP
              server on loopback speaking OpenAI chat-completions, which holds
              every request for a fixed 200 ms (--latency) and then answers
              correctly (`segment_like_an_llm`), so no episode is retried or
              falls back. The client's cache is off (cache_dir=None). Each
              repeat (--repeats, default 3) runs a serial pass (concurrency 1)
              and a concurrent one (--concurrency, default 8) back to back on
              fresh servers, alternating which goes first (A B, B A, ...); the
              ratio concurrent / serial episodes/s is taken within each repeat
              and the median of those paired ratios is reported. The ideal is
              N / ceil(N / concurrency) (8 for N=32, concurrency 8): the latency
              is all there is to hide. The server's peak of requests in flight
              shows the concurrency limit held. The stand-in listens with a
              queue of 64 (tests/chat_server.py), as real endpoints do.
  llm cache   a concurrent pass with a fresh temporary cache folder, run twice
              on one server: the first (cold) must send N requests and fills
              the cache, the second (warm) must send none and give the same
              pieces; both are timed.

Every LLM pass must send exactly N requests (cache off or cold) and give N
results with no failure or fallback; anything else stops the benchmark.

    ROS_DOMAIN_ID=79 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \\
        ./last run python bench/segment_throughput.py [--bags PATH] [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # chat_server: the project's loopback stand-in for an LLM

from chat_server import ChatServer, segment_like_an_llm  # noqa: E402

from last_ros.data import load_trajectories  # noqa: E402
from last_ros.segment import LLMConfig, Segmenter  # noqa: E402

DEFAULT_BAGS = ROOT / "runs" / "demo" / "bags"


class BenchError(RuntimeError):
    """The benchmark cannot give a valid figure: a pass sent the wrong requests or got unusable answers."""


def script(request, n):
    return 200, segment_like_an_llm(request), None


def loopback_server(latency_s: float) -> ChatServer:
    return ChatServer(script, delay_s=latency_s)


# --------------------------------------------------------------------------- passes


def rules_pass(trajs) -> dict:
    seg = Segmenter("rules")
    t0 = time.perf_counter()
    segments = sum(len(result.pieces) for _, result in seg.segment_all(trajs))
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "segments": segments}


def llm_pass(trajs, concurrency: int, server: ChatServer, cache_dir: Path | None, tag: str,
             expect_requests: int) -> dict:
    """One segment_all over `trajs` with the llm backend; checks the requests sent and the answers."""
    cfg = LLMConfig(base_url=server.base_url, model="bench", concurrency=concurrency, cache_dir=cache_dir,
                    backoff_s=0.05, max_retries=2, timeout_s=30.0)
    seg = Segmenter("llm", cfg)
    sent_before = len(server.requests)
    t0 = time.perf_counter()
    results = list(seg.segment_all(trajs))
    seconds = time.perf_counter() - t0
    sent = len(server.requests) - sent_before
    stats = seg.client.stats
    problems = []
    if len(results) != len(trajs):
        problems.append(f"{len(results)} results for {len(trajs)} episodes")
    bad = [r for _, r in results if r.fallback or r.failures]
    if bad:
        problems.append(f"{len(bad)} episode(s) failed or fell back (first: {bad[0].failures})")
    if sent != expect_requests or stats.requests != expect_requests:
        problems.append(f"the server saw {sent} request(s) and the client counted {stats.requests}; "
                        f"expected {expect_requests}")
    if problems:
        raise BenchError(f"llm pass {tag}: " + "; ".join(problems))
    pieces = {(t.provenance.bag, t.provenance.episode_id): r.pieces for t, r in results}
    return {"seconds": seconds, "rate": len(trajs) / seconds, "requests": sent, "cache_hits": stats.cache_hits,
            "retries": stats.retries, "pieces": pieces}


# --------------------------------------------------------------------------- report


def spread(values) -> str:
    return f"(repeats {min(values):.2f} to {max(values):.2f})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bags", type=Path, help=f"recorded bags (default: {DEFAULT_BAGS.relative_to(ROOT)} if present)")
    ap.add_argument("--rules-repeats", type=int, default=5, help="rules passes (default 5)")
    ap.add_argument("--llm-episodes", type=int, default=32, help="episodes for the llm passes (default 32)")
    ap.add_argument("--concurrency", type=int, default=8, help="requests in flight, concurrent pass (default 8)")
    ap.add_argument("--latency", type=float, default=0.2, help="seconds the server holds each request (default 0.2)")
    ap.add_argument("--repeats", type=int, default=3, help="serial/concurrent llm pairs (default 3)")
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    args = ap.parse_args(argv)
    if min(args.rules_repeats, args.llm_episodes, args.concurrency, args.repeats) < 1:
        ap.error("--rules-repeats, --llm-episodes, --concurrency and --repeats must be >= 1")
    if args.latency < 0:
        ap.error("--latency must be >= 0")

    bags = args.bags
    if bags is None:
        if not DEFAULT_BAGS.exists():
            print(f"no bags given and {DEFAULT_BAGS.relative_to(ROOT)} does not exist; make one with\n"
                  f"    ./last run last-record --demo\n"
                  f"or pass --bags PATH", file=sys.stderr)
            return 2
        bags = DEFAULT_BAGS
    if not bags.exists():
        ap.error(f"--bags {bags}: no such file or folder")

    t = time.perf_counter()
    trajs = load_trajectories(bags)
    load_s = time.perf_counter() - t
    if not trajs:
        print(f"FAILED: no complete episodes in {bags}", file=sys.stderr)
        return 1
    actions = sum(len(tr.actions) for tr in trajs)
    llm_trajs = trajs[:args.llm_episodes]
    n = len(llm_trajs)
    ideal = n / math.ceil(n / args.concurrency)

    print(f"segmentation throughput: {bags}")
    print(f"  {len(trajs)} episodes, {actions} actions (read in {load_s:.2f} s, not timed)")
    print(f"  {os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f}, Python {platform.python_version()}")
    print()

    # rules ------------------------------------------------------------------
    rules_rows = [rules_pass(trajs) for _ in range(args.rules_repeats)]
    rules_s = statistics.median(r["seconds"] for r in rules_rows)
    segments = rules_rows[0]["segments"]
    rules = {"episodes": len(trajs), "actions": actions, "segments": segments,
             "passes_s": [r["seconds"] for r in rules_rows], "median_s": rules_s, "episodes_per_s": len(trajs) / rules_s, "actions_per_s": actions / rules_s}
    print(f"rules backend, {len(trajs)} episodes, median of {args.rules_repeats} pass(es):")
    print(f"  {rules['episodes_per_s']:9.0f} episodes/s  {rules['actions_per_s']:9.0f} actions/s  "
          f"({rules_s * 1e3:.1f} ms a pass, passes {min(rules['passes_s']) * 1e3:.1f} to "
          f"{max(rules['passes_s']) * 1e3:.1f} ms; {segments / len(trajs):.1f} segments/episode)")
    print()

    # llm, serial vs concurrent ----------------------------------------------
    note = f" (the bags hold only {len(trajs)}; using all)" if len(trajs) < args.llm_episodes else ""
    print(f"llm backend, {n} episodes{note}, loopback server holding each request {args.latency * 1e3:.0f} ms, "
          f"cache off:")
    rows = []
    try:
        for r in range(args.repeats):
            order = ("serial", "concurrent") if r % 2 == 0 else ("concurrent", "serial")
            got = {}
            for which in order:
                c = 1 if which == "serial" else args.concurrency
                with loopback_server(args.latency) as server:
                    got[which] = llm_pass(llm_trajs, c, server, None, f"{which} r{r + 1}", n)
                    got[which]["max_in_flight"] = server.max_in_flight
            s, c = got["serial"], got["concurrent"]
            if s["pieces"] != c["pieces"]:
                raise BenchError(f"repeat {r + 1}: serial and concurrent passes gave different pieces")
            row = {"repeat": r + 1, "order": " then ".join(order),
                   "serial_s": s["seconds"], "serial_rate": s["rate"], "serial_max_in_flight": s["max_in_flight"],
                   "concurrent_s": c["seconds"], "concurrent_rate": c["rate"],
                   "concurrent_max_in_flight": c["max_in_flight"], "ratio": c["rate"] / s["rate"]}
            rows.append(row)
            print(f"  repeat {r + 1} ({row['order']}): serial {row['serial_s']:.2f} s "
                  f"(peak in flight {row['serial_max_in_flight']}), concurrency {args.concurrency} "
                  f"{row['concurrent_s']:.2f} s (peak in flight {row['concurrent_max_in_flight']}), "
                  f"ratio {row['ratio']:.2f}")
            sys.stdout.flush()

        # llm with a cache: cold then warm -------------------------------------
        cache = Path(tempfile.mkdtemp(prefix="last_ros_bench_cache_"))
        try:
            with loopback_server(args.latency) as server:
                cold = llm_pass(llm_trajs, args.concurrency, server, cache, "cache cold", n)
                warm = llm_pass(llm_trajs, args.concurrency, server, cache, "cache warm", 0)
                cache_peak = server.max_in_flight
        finally:
            shutil.rmtree(cache, ignore_errors=True)
        if warm["cache_hits"] != n or warm["pieces"] != cold["pieces"]:
            raise BenchError(f"cache warm: {warm['cache_hits']} cache hit(s) for {n} episodes, "
                             f"pieces {'same' if warm['pieces'] == cold['pieces'] else 'different'}")
    except BenchError as exc:
        print(f"\nFAILED: {exc}", file=sys.stderr)
        return 1

    med = {k: statistics.median(r[k] for r in rows)
           for k in ("serial_s", "serial_rate", "concurrent_s", "concurrent_rate", "ratio")}
    peak = max(r["concurrent_max_in_flight"] for r in rows)
    serial_peak = max(r["serial_max_in_flight"] for r in rows)
    held = "held" if peak <= args.concurrency and serial_peak <= 1 else "EXCEEDED"
    print()
    print(f"medians of {len(rows)} repeat(s), {n} episodes each:")
    print(f"  serial (concurrency 1)      {med['serial_rate']:7.2f} episodes/s  ({med['serial_s']:.2f} s)")
    print(f"  concurrency {args.concurrency:<2}              {med['concurrent_rate']:7.2f} episodes/s  "
          f"({med['concurrent_s']:.2f} s)")
    print(f"  ratio concurrent / serial   {med['ratio']:7.2f}  {spread([r['ratio'] for r in rows])}, ideal {ideal:.2f}")
    print(f"  peak requests in flight     {peak} (limit {args.concurrency}; serial {serial_peak}): limit {held}")
    print(f"llm with a cache, concurrency {args.concurrency}, {n} episodes:")
    print(f"  cold pass  {cold['requests']:3d} requests sent  {cold['seconds']:6.3f} s  {cold['rate']:9.2f} episodes/s")
    print(f"  warm pass  {warm['requests']:3d} requests sent  {warm['seconds']:6.3f} s  {warm['rate']:9.2f} episodes/s  "
          f"({warm['cache_hits']} cache hits, same pieces)")
    if held != "held":
        print(f"\nFAILED: the server saw {peak} requests in flight at concurrency {args.concurrency}", file=sys.stderr)
        return 1
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        strip = ("pieces",)
        args.json.write_text(json.dumps({
            "bags": str(bags), "rules": rules,
            "llm": {"episodes": n, "latency_s": args.latency, "concurrency": args.concurrency, "ideal_ratio": ideal,
                    "repeats": rows, "medians": med, "peak_in_flight": peak,
                    "cache": {"cold": {k: v for k, v in cold.items() if k not in strip},
                              "warm": {k: v for k, v in warm.items() if k not in strip},
                              "peak_in_flight": cache_peak}},
            "cpus": os.cpu_count(), "load_average": os.getloadavg()[0], "python": platform.python_version(),
        }, indent=2) + "\n")
        print(f"  figures written to {args.json}")
    print(f"ratio (concurrency {args.concurrency} / serial, median of {len(rows)}): {med['ratio']:.2f} "
          f"(ideal {ideal:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
