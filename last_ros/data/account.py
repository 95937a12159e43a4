"""The bridge's own account of the episodes it played, and a recording checked against it (ROS-free).

ROS 2 without SROS2 authenticates no one: any node on the graph can publish an Observation that
carries a run's id, and rclpy (Jazzy) gives a subscriber no publisher GID to tell it from the
bridge's. What a recorder took from the topic is therefore a claim; what env_bridge writes to its
account file, from its own process, is what the environment did. One JSON line per episode it ended:
its id, level, seed, the actions it applied, the final reward and flags, and a digest of every
observation it published. `disagreements()` holds a recording to it: an episode the bag has that the
bridge never played, one it played that the bag lacks, and one whose actions, outcome or observations
differ are each named, so an evaluation built on the bag fails instead of reporting a forged result.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np


def _feed(h, image, direction: int) -> None:
    """One observation into an episode's digest: its 7x7x3 grid, then its direction."""
    h.update(np.ascontiguousarray(image, np.uint8).tobytes())
    h.update(bytes([int(direction)]))


def observation_digest(images, directions) -> str:
    """sha256 over an episode's observations in order (the bridge's Account takes it step by step)."""
    h = hashlib.sha256()
    for image, direction in zip(images, directions):
        _feed(h, image, direction)
    return h.hexdigest()[:32]


class Account:
    """What a bridge writes: `begin()` at reset, `step()` for every observation the environment gave
    (the reset's included), `end()` when the episode is over. Each episode is one line, flushed at its
    end, so a killed bridge's account holds every episode it finished."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.file = open(self.path, "w", encoding="utf-8")  # a bridge's account is its run's: a new file
        self.episode: dict | None = None

    def begin(self, episode_id: int, level: str, seed: int) -> None:
        self.episode = {"episode_id": int(episode_id), "level": level, "seed": int(seed), "actions": []}
        self.seen = hashlib.sha256()  # observation_digest's, fed as the steps come

    def step(self, image, direction: int, action: int | None = None) -> None:
        """An observation the environment gave; `action`: the one applied to reach it (None at reset)."""
        if action is not None:
            self.episode["actions"].append(int(action))
        _feed(self.seen, image, direction)

    def end(self, reward: float, terminated: bool, truncated: bool) -> None:
        ep, self.episode = self.episode, None
        ep.update(reward=float(np.float32(reward)), terminated=bool(terminated), truncated=bool(truncated),
                  observations=self.seen.hexdigest()[:32])
        self.file.write(json.dumps(ep) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def read_account(path: str | Path) -> dict[int, dict]:
    """A bridge's account by episode id; a missing or damaged file is a ValueError naming it."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the bridge's account ({exc.strerror or exc})") from None
    out = {}
    for n, line in enumerate(lines, 1):
        try:
            ep = json.loads(line)
            out[int(ep["episode_id"])] = ep
        except (ValueError, KeyError, TypeError):
            if n == len(lines):
                continue  # the last line of a bridge killed while writing it: that episode is not in it
            raise ValueError(f"{path}:{n}: not a line of a bridge's account") from None
    return out


def disagreements(trajs, account: dict[int, dict], whole: bool = True) -> list[str]:
    """Every way the recorded episodes `trajs` (one bridge's) differ from that bridge's `account`: one line
    each, naming the episode. Empty: the recording is the bridge's. Not `whole`: episodes the bridge played
    that the recording lacks are none of them (a sitting cut short, resumed)."""
    problems, seen = [], set()
    for t in trajs:
        p = t.provenance
        ep = account.get(int(p.episode_id))
        where = f"episode {p.episode_id} ({p.level} seed {p.seed})"
        if ep is None:
            problems.append(f"{where}: recorded, but the bridge never played it")
            continue
        seen.add(int(p.episode_id))
        got = {"level": p.level, "seed": int(p.seed), "actions": [int(a) for a in t.actions],
               "reward": float(t.rewards[-1]) if len(t.rewards) else 0.0, "terminated": bool(t.terminated),
               "truncated": bool(t.truncated),
               "observations": observation_digest([*t.images, t.final_image], [*t.directions, t.final_direction])}
        wrong = [k for k, v in got.items() if ep.get(k) != v]
        if wrong:
            told = ", ".join(f"{k} {_short(got[k])} where the bridge says {_short(ep.get(k))}" for k in wrong)
            problems.append(f"{where}: {told}")
    for episode_id in sorted(set(account) - seen if whole else ()):
        ep = account[episode_id]
        problems.append(f"episode {episode_id} ({ep['level']} seed {ep['seed']}): the bridge played it "
                        f"({len(ep['actions'])} steps), the recording lacks it")
    return problems


def _short(value) -> str:
    if isinstance(value, list):
        return f"{len(value)} actions" if len(value) > 8 else str(value)
    return repr(value)


def listed(lines: list[str], most: int = 5) -> str:
    """The first `most` of `lines`, each on a line of its own, indented, and "..." where there are more."""
    return "\n  " + "\n  ".join(lines[:most]) + ("\n  ..." if len(lines) > most else "")


def audit(recordings, whole: bool = True) -> str:
    """Recordings, each (its name, its trajectories, its bridge's account file), against their accounts: ""
    where every one agrees, else a message with the count and the first few disagreements named."""
    problems = [f"{name}: {p}" for name, trajs, path in recordings
                for p in disagreements(trajs, read_account(path), whole)]
    if not problems:
        return ""
    return (f"{len(problems)} recorded episode(s) disagree with their bridge's own account (a message on the "
            "graph that was not the bridge's, a lost one, or a bag changed since):" + listed(problems))
