"""Initial segmentation (Sec. 4.1): one interface over the three backends.

    llm     an OpenAI-compatible endpoint, prompted as in the paper's App. B
    rules   the offline default (rules.py): same input as the LLM, deterministic
    expert  the BabyAI bot's recorded subgoals (an ablation)

An LLM reply that is not the requested format, or does not reproduce the
demonstration's actions in pieces of 1 to 5, is sent back once with the error
stated; if the second answer fails too, or the endpoint gives none, that
episode falls back to `rules` and is marked so.
"""

from __future__ import annotations

import queue
import threading
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

from . import prompt, rules, subgoals
from .llm import ChatClient, LLMConfig, LLMError, LLMUnreachable
from .parse import parse_reply
from .pieces import MAX_PIECE, InvalidSegmentation, Piece, check

BACKENDS = ("rules", "llm", "expert")
NO_REPLY_IN_A_ROW = 8  # episodes in a row the endpoint gave no reply to (it is down, or overloaded): the run stops
RULES_MODES = ("pieces", "subtasks")  # rules: the prompt's 1-5 action pieces, or whole subtasks


@dataclass
class Result:
    pieces: list[Piece]
    fallback: bool = False  # the LLM's answer was unusable: these are the rules' pieces
    failures: list[str] = field(default_factory=list)  # failure kinds, in the order they happened


class Segmenter:
    def __init__(self, backend: str = "rules", llm: LLMConfig | None = None, rules_mode: str = "pieces"):
        if backend not in BACKENDS:
            raise ValueError(f"unknown segmentation backend {backend!r}; choose from {', '.join(BACKENDS)}")
        if rules_mode not in RULES_MODES or (rules_mode != "pieces" and backend != "rules"):
            raise ValueError(f"rules mode {rules_mode!r}: one of {', '.join(RULES_MODES)}, and not 'pieces' only "
                             "with the rules backend")
        self.backend, self.subtasks = backend, rules_mode == "subtasks"
        self.llm = (llm or LLMConfig()) if backend == "llm" else None
        self.client = ChatClient(self.llm) if self.llm else None
        self.no_reply = 0  # episodes in a row the LLM gave no reply to (NO_REPLY_IN_A_ROW)

    @property
    def max_len(self) -> int | None:
        """The longest a piece may be: MAX_PIECE, or None for the expert's subgoals and whole subtasks."""
        return None if self.backend == "expert" or self.subtasks else MAX_PIECE

    def cancel(self) -> None:
        """Stop every request in flight (Ctrl-C); nothing more is sent."""
        if self.client is not None:
            self.client.cancel()

    @property
    def settings(self) -> dict:
        """What made the output; outputs with different settings are never mixed."""
        if self.backend == "rules":
            return {"backend": "rules", "rules_version": rules.VERSION, **({"rules": "subtasks"} if self.subtasks else {})}
        if self.backend == "expert":
            return {"backend": "expert"}
        return {"backend": "llm", "endpoint": self.llm.endpoint, "model": self.llm.model,
                "temperature": self.llm.temperature, "prompt": prompt.prompt_hash(),
                "fallback": f"rules v{rules.VERSION}"}

    def segment(self, traj) -> Result:
        if self.backend == "rules" and self.subtasks:
            pieces = rules.segment(traj.goal, traj.actions, subtasks=True)
            check(pieces, traj.actions, max_len=self.max_len)
            return Result(pieces)
        if self.backend == "rules":
            return Result(rules.segment(traj.goal, traj.actions))
        if self.backend == "expert":
            pieces = subgoals.segment(traj.actions, traj.subgoals, traj.source, traj.goal)
            check(pieces, traj.actions, max_len=self.max_len)
            return Result(pieces)
        return self._ask(traj)

    def _ask(self, traj) -> Result:
        messages = prompt.messages(traj.goal, traj.actions)
        failures = []
        for attempt in range(2):
            try:
                reply = self.client.complete(messages)
                self.no_reply = 0
            except LLMUnreachable:
                raise
            except LLMError as exc:
                failures.append(exc.kind)
                if not attempt and exc.kind != "cancelled":
                    self.no_reply += 1  # one count per episode; concurrent workers may race it by one
                    if self.no_reply >= NO_REPLY_IN_A_ROW:
                        raise LLMUnreachable(exc.kind, f"{self.llm.endpoint}: no reply to {self.no_reply} episodes "
                                             f"in a row (the last: {exc}); stopping") from None
                break
            try:
                pieces = parse_reply(reply)
                check(pieces, traj.actions)
                return Result(pieces, failures=failures)
            except InvalidSegmentation as exc:
                error = exc
            except Exception as exc:  # noqa: BLE001 - no reply may crash the run: it is a failure like the rest
                error = InvalidSegmentation(f"unparsable ({type(exc).__name__})",
                                            "the reply could not be read; answer with the dictionary only")
            failures.append(error.kind)
            messages = messages + [{"role": "assistant", "content": reply},
                                   {"role": "user", "content": prompt.RETRY.format(error=error)}]
        return Result(rules.segment(traj.goal, traj.actions), fallback=True, failures=failures)

    def segment_all(self, trajs: Iterable) -> Iterator[tuple[object, Result]]:
        """(trajectory, result) pairs; an LLM is asked up to `concurrency` requests at a time."""
        if self.backend != "llm":
            for traj in trajs:
                yield traj, self.segment(traj)
            return
        # Daemon workers, not a ThreadPoolExecutor (whose threads the interpreter joins at exit): on
        # Ctrl-C the client is cancelled, requests in flight end within a second and nothing new goes out.
        todo, done = queue.Queue(), queue.Queue()
        trajs = list(trajs)
        for t in trajs:
            todo.put(t)

        def work():
            while True:
                try:
                    t = todo.get_nowait()
                except queue.Empty:
                    return
                try:
                    done.put((t, self.segment(t), None))
                except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
                    done.put((t, None, exc))

        for _ in range(min(self.llm.concurrency, len(trajs))):
            threading.Thread(target=work, daemon=True).start()
        try:
            for _ in trajs:
                while True:
                    try:  # a timed wait: a Ctrl-C that the kernel hands to a worker thread is still seen here
                        t, result, exc = done.get(timeout=0.2)
                        break
                    except queue.Empty:
                        continue
                if exc is not None:
                    raise exc
                yield t, result
        finally:
            self.client.cancel()  # interrupted or not, no request outlives the run


@dataclass
class Summary:
    """The closing summary of a segmentation run."""

    episodes: int = 0
    segments: int = 0
    actions: int = 0
    fallbacks: int = 0
    failures: Counter = field(default_factory=Counter)
    per_level: dict = field(default_factory=dict)  # level -> [episodes, segments, actions]
    cap: int | None = MAX_PIECE  # the longest a segment may be (None: no cap, the expert's and subtasks)

    def add(self, traj, result: Result) -> None:
        self.count(traj.provenance.level, len(result.pieces), len(traj.actions), result.fallback, result.failures)

    def add_stored(self, record: dict) -> None:
        """An episode segmented by an earlier run (a line of store.py's output)."""
        self.count(record["level"], len(record["pieces"]), record["n_actions"], record.get("fallback", False),
                   record.get("failures", []))

    def count(self, level: str, segments: int, actions: int, fallback: bool, failures) -> None:
        self.episodes += 1
        self.segments += segments
        self.actions += actions
        self.fallbacks += bool(fallback)
        self.failures.update(failures)
        row = self.per_level.setdefault(level, [0, 0, 0])
        row[0] += 1
        row[1] += segments
        row[2] += actions

    def table(self, per_level: bool = True) -> str:
        lines = []
        if per_level and self.per_level:
            lines.append(f"{'level':<34} {'episodes':>8} {'segments/ep':>11} {'mean length':>11}")
            for lv in sorted(self.per_level):
                e, s, a = self.per_level[lv]
                lines.append(f"{lv:<34} {e:>8} {s / e:>11.1f} {a / max(s, 1):>11.2f}")
            lines.append("")
        lines.append(f"episodes   {self.episodes}, {self.segments / max(self.episodes, 1):.1f} segments per episode, "
                     f"mean segment length {self.actions / max(self.segments, 1):.2f} actions"
                     + (f" (max {self.cap})" if self.cap else " (no cap)"))
        kinds = ", ".join(f"{k} {n}" for k, n in self.failures.most_common()) or "none"
        lines.append(f"failures   {kinds}; fallbacks to rules: {self.fallbacks}")
        return "\n".join(lines)
