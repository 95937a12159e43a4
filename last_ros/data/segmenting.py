"""Step 1 over bags as one call: run(SegmentConfig) segments the demonstrations of the bags and stores them
beside each bag (`<bag>/segmentation/<name>.jsonl`), resuming an earlier run with the same settings and
refusing to add to one made with others. last-segment, last-demo and last-experiment call it. (Here and not
in segment/, which is below the bags' readers.)"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from ..progress import Progress
from ..runs import Stopped
from ..segment.config import SegmentConfig
from ..segment.segmenter import Segmenter, Summary


class SegmentStopped(Stopped):
    """A run that stopped early with everything it stored kept; `status` is last-segment's exit status."""


@dataclass
class SegmentResult:
    summary: Summary  # of the whole stored segmentation, earlier runs' episodes too
    name: str
    bag_files: int
    segmented: int  # this run
    already: int  # done by an earlier run
    retried: int  # an earlier run's fallbacks asked again
    seconds: float
    requests: str = ""  # the LLM client's counts, where it ran
    refused: str = ""  # why the result is not the LLM's segmentation (too many fallbacks); "" when it is

    def lines(self) -> str:
        """The closing summary last-segment prints."""
        speed = f" at {self.segmented / max(self.seconds, 1e-9):.0f} episodes/s" if self.segmented else ""
        stored = (f"stored     '{self.name}' beside {self.bag_files} bag file(s)"
                  + (f"; {self.already} episode(s) were already done" if self.already else "")
                  + (f"; {self.retried} earlier fallback(s) asked again" if self.retried else ""))
        return "\n".join([self.summary.table(), f"this run   {self.segmented} episode(s) segmented{speed}"
                          + (f"; {self.requests}" if self.requests else ""), stored])


def run(cfg: SegmentConfig, progress: bool = True) -> SegmentResult:
    """Segment and store; SegmentStopped on a bag that cannot be read or written, an LLM gone or a full disk
    (what was stored before stays, whole); KeyboardInterrupt passes on with the episodes done kept."""
    from ..segment.llm import LLMUnreachable
    from ..segment.store import SegmentationMismatch, Writer
    from . import BagError, find_bags, load_trajectories

    cfg.check()
    segmenter = Segmenter(cfg.backend, cfg.llm, cfg.rules)
    name, llm = cfg.stored_name, cfg.backend == "llm"
    try:
        files = find_bags([Path(b) for b in cfg.bags])
        # Every bag is read before anything is written: a foreign or unreadable one stops the run with
        # nothing stored, rather than leaving headers without episodes beside the good ones.
        episodes = {path: load_trajectories(path) for path in files}
        writers, todo, already, retried = {}, [], 0, set()
        for path in files:
            writers[path] = writer = Writer(path, name, segmenter.settings)
            for traj in episodes[path]:
                record = writer.done.get(traj.provenance.episode_id)
                if record is not None and record.get("fallback") and llm and not cfg.keep_fallbacks:
                    retried.add((path, traj.provenance.episode_id))  # the LLM failed last time: ask again
                    todo.append(traj)
                elif record is not None:
                    already += 1
                else:
                    todo.append(traj)
    except (BagError, SegmentationMismatch, OSError) as exc:  # OSError: a header that could not be written
        raise SegmentStopped(str(exc), 2) from None

    summary = Summary(cap=segmenter.max_len)
    for path, w in writers.items():
        for episode_id, record in w.done.items():
            if (path, episode_id) not in retried:
                summary.add_stored(record)
    t0 = time.perf_counter()
    bar = Progress(len(todo), f"segmenting ({cfg.backend})", "ep", progress)
    # An LLM's fallbacks are stored once the endpoint has answered since: a run that stops because it is
    # gone (LLMUnreachable) stores none of the rules' pieces it fell back to on the way.
    held = []

    def store(pairs):
        for traj, result in pairs:
            writers[Path(traj.provenance.bag)].add(traj, result)
            summary.add(traj, result)
    try:
        for traj, result in segmenter.segment_all(todo):
            if result.fallback and llm:
                held.append((traj, result))
                bar.set_postfix(fallbacks=summary.fallbacks + len(held))
            else:
                store(held + [(traj, result)])
                held = []
            bar.update(1)
        store(held)  # the run ended: they stay marked, and a later run asks them again
    except LLMUnreachable as exc:
        segmenter.cancel()
        raise SegmentStopped(f"{exc}\nstopped: nothing the LLM did not produce is stored under '{name}' ({len(held)} "
                             f"episode(s) fallen back to rules on the way left out; the {summary.episodes} stored "
                             "kept); the same command goes on once it answers", 1) from None
    except KeyboardInterrupt:
        segmenter.cancel()
        raise
    except OSError as exc:  # a full disk: the episodes stored before it stay, whole
        segmenter.cancel()
        raise SegmentStopped(f"{exc}; the {summary.episodes} episode(s) stored before it are kept; run again to go "
                             "on", 2) from None
    finally:
        bar.close()
        for w in writers.values():
            w.close()
    result = SegmentResult(summary, name, len(files), len(todo), already, len(retried), time.perf_counter() - t0)
    if segmenter.client:
        s = segmenter.client.stats
        result.requests = f"{s.requests} requests ({s.retries} retries), {s.cache_hits} cache hits"
    if llm and summary.fallbacks > cfg.max_fallbacks * summary.episodes:
        result.refused = (f"{summary.fallbacks} of {summary.episodes} episodes fell back to rules, more than "
                          f"--max-fallbacks {cfg.max_fallbacks:g}: '{name}' is not the LLM's segmentation (its "
                          "episodes are kept; the same command asks the fallen-back ones again)")
    return result
