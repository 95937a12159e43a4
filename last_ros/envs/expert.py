"""minigrid's BabyAIBot as a demonstrator, bounded by its own planning work.

The bot can loop forever in `replan()` on some seeds, pushing subgoals and
searching the grid again and again (its memory growing as it goes). Each
episode gets a budget counted in the bot's own work: the grid cells its
breadth-first searches expand (`bot.bfs_step_counter`). A search that would
start past the budget raises ExpertOverBudget and the caller skips the seed.
Counted in work, not seconds, the same level and seed is skipped or kept on
any machine under any load, so a recording is a function of its command.

Over the 89 levels the bot solves, 50-60 seeds each, a finished episode
expanded at most about 74,000 cells (GoToImpUnlock, BossLevel; median 356);
the default budget is about 14 times that, some 3-5 s of compute. A hanging
seed passes it within seconds. A wall-clock watchdog (SIGALRM, main thread
only) remains for a loop that would not search at all; none has been seen,
and a seed it stops is reported apart, since that skip depends on the load.
"""

from __future__ import annotations

import signal
import threading

from .babyai import Episode

PLANNING_BUDGET = 1_000_000  # grid cells the bot's searches may expand in one episode
WATCHDOG_S = 120.0  # wall-clock seconds of one bot call before it counts as stalled


class ExpertError(RuntimeError):
    """The bot cannot demonstrate this episode: the caller skips the seed."""


class ExpertOverBudget(ExpertError):
    """The bot used up its planning budget for this episode (it loops on some seeds)."""


class ExpertStalled(ExpertError):
    """A bot call ran past the wall-clock watchdog without using up its planning budget."""


class ExpertFailure(ExpertError):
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


def bound_bot(bot, budget: int):
    """`bot` with every search refused once its searches have expanded `budget` grid cells in all
    (ExpertOverBudget), checked before a search, so the budget is overshot by at most one search of the grid.
    The bound is an attribute of this one bot: `unbound_bot` takes it off before the bot is copied."""
    search = type(bot)._breadth_first_search.__get__(bot)  # every search of the bot goes through it (minigrid 3.2)

    def bounded_search(*args, **kwargs):
        if bot.bfs_step_counter >= budget:
            raise ExpertOverBudget(f"{bot.bfs_step_counter} cells searched, budget {budget}")
        return search(*args, **kwargs)

    bot._breadth_first_search = bounded_search
    return bot


def unbound_bot(bot):
    """`bot` without bound_bot's bound (a deep copy of a bound bot would search through the original)."""
    bot.__dict__.pop("_breadth_first_search", None)
    return bot


def _raise_stalled(signum, frame):
    raise ExpertStalled()


class Expert:
    """BabyAIBot on an `Episode`; `act()` returns the bot's action and subgoal.

    `budget` bounds the grid cells the bot's searches expand per episode (`work`
    is what it has used so far)."""

    def __init__(self, episode: Episode, budget: int = PLANNING_BUDGET, watchdog_s: float = WATCHDOG_S):
        if int(budget) < 1:
            raise ValueError(f"planning budget {budget}: must be >= 1 cell")
        self.episode = episode
        self.budget = int(budget)
        self.watchdog_s = float(watchdog_s)
        self.bot = None

    @property
    def work(self) -> int:
        """Grid cells the bot's searches expanded in this episode so far."""
        return self.bot.bfs_step_counter if self.bot is not None else 0

    def start(self) -> None:
        """Call after `episode.reset()`: the bot plans from the mission at construction."""
        from .bot import Bot

        self.bot = None
        bot = self._guarded(lambda: Bot(self.episode.env))
        self.bot = bound_bot(bot, self.budget)

    def act(self) -> tuple[int, str]:
        action = self._guarded(self.bot.replan)
        subgoal = describe_subgoal(self.bot.stack[-1]) if self.bot.stack else ""
        return int(action), subgoal

    def _guarded(self, fn):
        use_alarm = threading.current_thread() is threading.main_thread()
        if use_alarm:
            previous = signal.signal(signal.SIGALRM, _raise_stalled)
            signal.setitimer(signal.ITIMER_REAL, self.watchdog_s)
        try:
            return fn()
        except ExpertError:
            raise
        except Exception as exc:  # the bot's own assertion errors and the like
            raise ExpertFailure(f"{type(exc).__name__}: {exc}") from exc
        finally:
            if use_alarm:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, previous)


def demonstrate(level: str, seed: int, budget: int = PLANNING_BUDGET, max_steps: int | None = None):
    """Run the bot in-process for one episode: (steps, actions, subgoals).

    The reference that recorded bags are checked against, and the baseline of
    the recording benchmark. Raises ExpertOverBudget, ExpertStalled or ExpertFailure.
    """
    episode = Episode(level, max_steps)
    try:
        steps = [episode.reset(seed)]
        expert = Expert(episode, budget)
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
