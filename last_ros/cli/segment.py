"""last-segment: the initial segmentation of recorded demonstrations (paper Sec. 4.1).

Reads bags, cuts each demonstration into pieces of 1 to 5 actions with a
description each, and stores them beside each bag under a name
(`<bag>/segmentation/<name>.jsonl`). A run resumes where an earlier one with
the same settings stopped, and refuses to add to one made with other settings.

    last-segment data/demos                                   # offline rules
    last-segment data/demos --rules subtasks                  # whole subtasks, no 5-action cap (a study)
    OPENAI_API_KEY=... last-segment data/demos --backend llm --base-url https://api.openai.com/v1 --model gpt-4o
    last-segment data/demos --backend llm --base-url http://localhost:11434/v1 --model llama3   # Ollama
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..progress import Progress


def parse_args(argv=None):
    from ..options import add_dataclass_options
    from ..segment.llm import LLMConfig
    from ..segment.store import MAX_FALLBACK_SHARE

    ap = argparse.ArgumentParser(prog="last-segment", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 2)[2])
    ap.add_argument("bags", nargs="+", type=Path, help="bag folders, .mcap files or folders of bags")
    ap.add_argument("--backend", default="rules", choices=("rules", "llm", "expert"),
                    help="rules: offline, an annotator's rules on what the LLM would see (the mission and the actions in "
                         "words); llm: an OpenAI-compatible endpoint (below); expert: the runs of actions under each "
                         "of the bot's recorded subgoals (default: %(default)s)")
    ap.add_argument("--rules", default="pieces", choices=("pieces", "subtasks"),
                    help="rules backend: pieces of 1-5 actions as the paper's prompt asks (the default), or whole "
                         "subtasks, one per mission clause and interaction (stored as 'subtasks' unless --name)")
    ap.add_argument("--name", help="name of the stored segmentation (default: the backend's name)")
    llm = ap.add_argument_group("llm backend (any OpenAI-compatible chat-completions endpoint)")
    add_dataclass_options(llm, LLMConfig)
    llm.add_argument("--no-cache", action="store_true", help="neither read nor write the reply cache")
    llm.add_argument("--keep-fallbacks", action="store_true",
                     help="leave episodes that fell back to rules as they are (by default a run asks again)")
    llm.add_argument("--max-fallbacks", type=float, default=MAX_FALLBACK_SHARE, metavar="SHARE",
                     help="exit 1 when more than this share of the stored episodes fell back to rules (an "
                          "endpoint down, a model that cannot follow the format); last-train refuses such a "
                          f"segmentation above {MAX_FALLBACK_SHARE:g} (default: %(default)s)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar or lines")
    return ap, ap.parse_args(argv)


def main(argv=None) -> int:
    from ..data import BagError, find_bags, load_trajectories
    from ..options import dataclass_from_args
    from ..segment.llm import LLMConfig, LLMUnreachable
    from ..segment.segmenter import Segmenter, Summary
    from ..segment.store import SegmentationMismatch, Writer

    ap, args = parse_args(argv)
    config = dataclass_from_args(LLMConfig, args, **({"cache_dir": None} if args.no_cache else {}))
    if args.backend == "llm":
        try:
            config.check()  # before any bag is read or any request sent
        except ValueError as exc:
            ap.error(str(exc))
    if args.rules != "pieces" and args.backend != "rules":
        ap.error(f"--rules {args.rules}: with --backend rules only")
    segmenter = Segmenter(args.backend, config, args.rules)
    name = args.name or ("subtasks" if args.rules == "subtasks" else args.backend)
    try:
        files = find_bags(args.bags)
        # Every bag is read before anything is written: a foreign or unreadable one stops the run with
        # nothing stored, rather than leaving headers without episodes beside the good ones.
        episodes = {path: load_trajectories(path) for path in files}
        writers, todo, already, retried = {}, [], 0, set()
        for path in files:
            writers[path] = writer = Writer(path, name, segmenter.settings)
            for traj in episodes[path]:
                record = writer.done.get(traj.provenance.episode_id)
                if record is not None and record.get("fallback") and args.backend == "llm" and not args.keep_fallbacks:
                    retried.add((path, traj.provenance.episode_id))  # the LLM failed last time: ask again
                    todo.append(traj)
                elif record is not None:
                    already += 1
                else:
                    todo.append(traj)
    except (BagError, SegmentationMismatch, OSError) as exc:  # OSError: a header that could not be written
        print(f"last-segment: {exc}", file=sys.stderr)
        return 2

    # of the whole stored segmentation: earlier runs' episodes too
    summary = Summary(cap=segmenter.max_len)
    for path, w in writers.items():
        for episode_id, record in w.done.items():
            if (path, episode_id) not in retried:
                summary.add_stored(record)
    t0 = time.perf_counter()
    bar = Progress(len(todo), f"segmenting ({args.backend})", "ep", not args.no_progress)
    # An LLM's fallbacks are stored once the endpoint has answered since: a run that stops because it is
    # gone (LLMUnreachable) stores none of the rules' pieces it fell back to on the way.
    held = []

    def store(pairs):
        for traj, result in pairs:
            writers[Path(traj.provenance.bag)].add(traj, result)
            summary.add(traj, result)
    try:
        for traj, result in segmenter.segment_all(todo):
            if result.fallback and args.backend == "llm":
                held.append((traj, result))
                bar.set_postfix(fallbacks=summary.fallbacks + len(held))
            else:
                store(held + [(traj, result)])
                held = []
            bar.update(1)
        store(held)  # the run ended: they stay marked, and a later run asks them again
    except LLMUnreachable as exc:
        segmenter.cancel()
        print(f"\nlast-segment: {exc}\nstopped: nothing the LLM did not produce is stored under '{name}' "
              f"({len(held)} episode(s) fallen back to rules on the way left out; the {summary.episodes} stored "
              "kept); the same command goes on once it answers", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        segmenter.cancel()
        print("\ninterrupted: the episodes done so far are kept; run again to resume", file=sys.stderr)
        return 130
    except OSError as exc:  # a full disk: the episodes stored before it stay, whole
        segmenter.cancel()
        print(f"\nlast-segment: {exc}; the {summary.episodes} episode(s) stored before it are kept; run again "
              "to go on", file=sys.stderr)
        return 2
    finally:
        bar.close()
        for w in writers.values():
            w.close()
    wall = time.perf_counter() - t0
    print()
    print(summary.table())
    line = f"this run   {len(todo)} episode(s) segmented" + (f" at {len(todo) / max(wall, 1e-9):.0f} episodes/s"
                                                               if todo else "")
    if segmenter.client:
        s = segmenter.client.stats
        line += f"; {s.requests} requests ({s.retries} retries), {s.cache_hits} cache hits"
    print(line)
    print(f"stored     '{name}' beside {len(files)} bag file(s)" + (f"; {already} episode(s) were already done"
                                                                    if already else "")
          + (f"; {len(retried)} earlier fallback(s) asked again" if retried else ""))
    if args.backend == "llm" and summary.fallbacks > args.max_fallbacks * summary.episodes:
        print(f"last-segment: {summary.fallbacks} of {summary.episodes} episodes fell back to rules, more than "
              f"--max-fallbacks {args.max_fallbacks:g}: '{name}' is not the LLM's segmentation (its episodes are "
              "kept; the same command asks the fallen-back ones again)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
