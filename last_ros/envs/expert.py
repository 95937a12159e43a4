"""minigrid's BabyAIBot as a demonstrator, bounded in time.

The bot can loop forever in `replan()` on some seeds (its memory growing as it
goes). Each episode gets a budget of bot compute time; SIGALRM interrupts a
replan that overruns it, and the caller skips the seed. The bot is pure
Python, so the signal is handled between bytecodes inside its loop.
"""

from __future__ import annotations

import signal
import threading
import time

from .babyai import Episode


class ExpertTimeout(RuntimeError):
    """The bot used up its time budget for this episode (it hangs on some seeds)."""


class ExpertFailure(RuntimeError):
    """The bot raised: it cannot demonstrate this episode."""


def describe_subgoal(subgoal) -> str:
    """A bot subgoal in words: 'GoNextTo(red ball)', 'Open', 'Explore', 'GoNextTo(3, 4)'."""
    name = type(subgoal).__name__.removesuffix("Subgoal")
    datum = subgoal.datum
    if datum is None:
        return name
    if hasattr(datum, "type"):  # an ObjDesc or a WorldObj
        words = " ".join(w for w in (getattr(datum, "color", None), datum.type) if w)
        return f"{name}({words})"
    try:
        x, y = (int(v) for v in datum)
        return f"{name}({x}, {y})"
    except (TypeError, ValueError):
        return f"{name}({datum})"


def _raise_timeout(signum, frame):
    raise ExpertTimeout()


class Expert:
    """BabyAIBot on an `Episode`; `act()` returns the bot's action and subgoal.

    `budget_s` bounds the bot's compute time per episode. The alarm needs the
    main thread; elsewhere the budget is checked between calls only.
    """

    def __init__(self, episode: Episode, budget_s: float = 5.0):
        self.episode = episode
        self.budget_s = float(budget_s)
        self.bot = None
        self.used_s = 0.0

    def start(self) -> None:
        """Call after `episode.reset()`: the bot plans from the mission at construction."""
        from minigrid.utils.baby_ai_bot import BabyAIBot

        self.used_s = 0.0
        self.bot = self._bounded(lambda: BabyAIBot(self.episode.env))

    def act(self) -> tuple[int, str]:
        action = self._bounded(self.bot.replan)
        subgoal = describe_subgoal(self.bot.stack[-1]) if self.bot.stack else ""
        return int(action), subgoal

    def _bounded(self, fn):
        remaining = self.budget_s - self.used_s
        if remaining <= 0:
            raise ExpertTimeout()
        use_alarm = threading.current_thread() is threading.main_thread()
        if use_alarm:
            previous = signal.signal(signal.SIGALRM, _raise_timeout)
            signal.setitimer(signal.ITIMER_REAL, remaining)
        t0 = time.perf_counter()
        try:
            return fn()
        except ExpertTimeout:
            raise
        except Exception as exc:  # the bot's own assertion errors and the like
            raise ExpertFailure(f"{type(exc).__name__}: {exc}") from exc
        finally:
            if use_alarm:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, previous)
            self.used_s += time.perf_counter() - t0


def demonstrate(level: str, seed: int, budget_s: float = 5.0, max_steps: int | None = None):
    """Run the bot in-process for one episode: (steps, actions, subgoals).

    The reference that recorded bags are checked against, and the baseline of
    the recording benchmark. Raises ExpertTimeout or ExpertFailure.
    """
    episode = Episode(level, max_steps)
    try:
        steps = [episode.reset(seed)]
        expert = Expert(episode, budget_s)
        expert.start()
        actions, subgoals = [], []
        while not steps[-1].done:
            action, subgoal = expert.act()
            actions.append(action)
            subgoals.append(subgoal)
            steps.append(episode.step(action))
        return steps, actions, subgoals
    finally:
        episode.close()
