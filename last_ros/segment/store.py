"""Segmentations stored beside their bags, keyed to the episodes they came from.

`<bag folder>/segmentation/<name>.jsonl`, one per MCAP file: a header line
with the settings that made it (backend, model, endpoint, prompt hash), then
one line per episode: its id, level, seed, number of actions and its pieces as
[description, length] pairs. Lines are appended and flushed as episodes are
done, so an interrupted run keeps its work and resumes; a run with other
settings under the same name is refused, never mixed in.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

from ..outputs import not_written, write_whole
from .parse import printable
from .pieces import Piece, beta_bar_and_g


FALLBACK = "rules (fallback)"  # Trajectory.segmentation of an episode the LLM did not segment
MAX_FALLBACK_SHARE = 0.1  # more episodes fallen back than this, and an LLM segmentation is not the LLM's


def check_fallbacks(trajs, name: str) -> None:
    """A segmentation named `name` whose episodes fell back to rules in more than MAX_FALLBACK_SHARE of
    them (an endpoint that was down) would pass rules pieces off as the LLM's: a SegmentationMismatch."""
    fell = sum(t.segmentation == FALLBACK for t in trajs)
    if trajs and fell > MAX_FALLBACK_SHARE * len(trajs):
        raise SegmentationMismatch(f"segmentation {name!r}: {fell} of {len(trajs)} episodes fell back to rules "
                                   f"(more than {MAX_FALLBACK_SHARE:.0%}): the LLM did not make it. Run last-segment "
                                   "again (it asks those episodes again) or train on --segmentation rules")


class SegmentationMismatch(ValueError):
    """Stored segmentations that do not belong together, or to these episodes."""


def path_for(mcap: str | Path, name: str) -> Path:
    mcap = Path(mcap)
    return mcap.parent / "segmentation" / f"{name}.jsonl"


def load(mcap: str | Path, name: str) -> tuple[dict | None, dict[int, dict]]:
    """(settings, {episode_id: entry}) of a stored segmentation; (None, {}) if there is none."""
    path = path_for(mcap, name)
    if not path.is_file():
        return None, {}
    settings, entries = None, {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except ValueError:
                if n > 1 and not line.endswith("\n"):
                    break  # a last line cut short by a crash: that episode is redone
                raise SegmentationMismatch(f"{path}:{n}: not JSON") from None
            if n == 1:
                settings = record.get("settings")
                if settings is None:
                    raise SegmentationMismatch(f"{path}: no settings header; not a last_ros segmentation")
            else:
                bad = [d for d, _ in record.get("pieces", []) if not isinstance(d, str) or not printable(d)]
                if bad:  # stored before replies were checked, or edited by hand
                    raise SegmentationMismatch(f"{path}:{n}: description {bad[0]!r} is not printable text; delete "
                                               "the line (last-segment does that episode again)")
                entries[record["episode_id"]] = record
    return settings, entries


class Writer:
    """Appends segmentations of one MCAP file's episodes under a name."""

    def __init__(self, mcap: str | Path, name: str, settings: dict):
        self.path = path_for(mcap, name)
        existing, self.done = load(mcap, name)
        if existing is not None and existing != settings:
            raise SegmentationMismatch(
                f"{self.path} was made with other settings ({_diff(existing, settings)}); "
                f"use another --name, or delete it to redo it")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.new = existing is None  # made by this run: closed with no episode, it goes again (close)
        if existing is None:  # the header whole, or no file at all
            write_whole(self.path, (json.dumps({"settings": settings}) + "\n").encode())
        data = self.path.read_bytes()
        if not data.endswith(b"\n"):  # drop a last line cut short by a crash before appending
            with open(self.path, "r+b") as f:
                f.truncate(data.rfind(b"\n") + 1)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)

    def _write(self, record: dict) -> None:
        """One line, whole or not at all: on a failure (a full disk) what was written of it is cut off again
        and an OSError names the file; the lines before it stay."""
        line = (json.dumps(record) + "\n").encode()
        size = os.fstat(self._fd).st_size
        try:
            rest = memoryview(line)
            while rest:  # a short write is followed by one that says why (a full disk, a size limit)
                n = os.write(self._fd, rest)
                if n == 0:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                rest = rest[n:]
        except OSError as exc:
            os.ftruncate(self._fd, size)
            raise not_written(self.path, exc) from None

    def add(self, traj, result) -> None:
        record = {"episode_id": traj.provenance.episode_id, "level": traj.provenance.level,
                  "seed": traj.provenance.seed, "n_actions": len(traj.actions),
                  "pieces": [[p.description, len(p.actions)] for p in result.pieces]}
        if result.fallback or result.failures:
            record.update(fallback=result.fallback, failures=result.failures)
        self._write(record)
        self.done[record["episode_id"]] = record

    def close(self) -> None:
        """Done writing; a file this run made and stored no episode in is removed (a run that stopped at
        its first request leaves no segmentation of that name behind)."""
        os.close(self._fd)
        if self.new and not self.done:
            self.path.unlink(missing_ok=True)


def _diff(a: dict, b: dict) -> str:
    keys = sorted(set(a) | set(b))
    return "; ".join(f"{k}: {a.get(k)!r} there, {b.get(k)!r} now" for k in keys if a.get(k) != b.get(k))


def segment_command(paths, name: str) -> str:
    """The last-segment command that stores the segmentation `name` beside the bags at `paths`."""
    how = {"rules": "", "llm": " --backend llm", "expert": " --backend expert", "subtasks": " --rules subtasks"}
    return f"last-segment {' '.join(map(str, paths))}" + how.get(name, f" --name {name}")


def attach(trajs: list, mcap: str | Path, name: str, settings_seen: dict) -> None:
    """Set beta_bar and g on `trajs` (all from `mcap`) from the stored segmentation `name`."""
    settings, entries = load(mcap, name)
    path = path_for(mcap, name)
    if settings is None:
        exc = SegmentationMismatch(f"{path}: missing; run `{segment_command([Path(mcap).parent], name)}`")
        exc.missing = name  # the caller may name every bag it was given instead (cli/train)
        raise exc
    first = settings_seen.setdefault("settings", (settings, path))
    if first[0] != settings:
        raise SegmentationMismatch(f"segmentations '{name}' were made with different settings: {first[1]} and "
                                   f"{path} ({_diff(first[0], settings)}); they are not mixed")
    for traj in trajs:
        entry = entries.get(traj.provenance.episode_id)
        if entry is None:
            raise SegmentationMismatch(f"{path}: no entry for episode {traj.provenance.episode_id} "
                                       f"({traj.provenance.level} seed {traj.provenance.seed}); "
                                       f"run last-segment again to complete it")
        if (entry["n_actions"], entry["level"], entry["seed"]) != (len(traj.actions), traj.provenance.level,
                                                                   traj.provenance.seed):
            raise SegmentationMismatch(f"{path}: episode {traj.provenance.episode_id} does not match the bag "
                                       f"(stored {entry['level']} seed {entry['seed']}, {entry['n_actions']} actions)")
        lengths = [n for _, n in entry["pieces"]]
        if any(not isinstance(n, int) or n < 1 for n in lengths) or sum(lengths) != len(traj.actions):
            raise SegmentationMismatch(f"{path}: episode {traj.provenance.episode_id} ({traj.provenance.level} seed "
                                       f"{traj.provenance.seed}): its pieces, of lengths {lengths[:8]}"
                                       f"{' ...' if len(lengths) > 8 else ''}, do not cover its {len(traj.actions)} "
                                       "actions; segment it again (last-segment) or mend the file")
        pieces, t = [], 0
        for desc, n in entry["pieces"]:
            pieces.append(Piece(desc, tuple(int(a) for a in traj.actions[t:t + n])))
            t += n
        traj.beta_bar, traj.g = beta_bar_and_g(pieces)
        traj.segmentation = entry.get("fallback") and FALLBACK or settings["backend"]
