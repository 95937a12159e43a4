"""A look-ahead oracle over a skill library: what a high level could reach with it (ROS-free).

The oracle replaces p; pi executes as usual. A decision is due at the start
of an episode and whenever the skill in force has run H steps or caused a
subgoal event (envs/events.py). At each decision it tries every kept skill in
a copy of the environment (pi's key/value cache copied with it, the copies in
one batch), each until its first event, H steps or the episode's end, and
keeps the skill that completes the bot's current subgoal soonest; if none
does, the one after which the bot's remaining path to success is shortest.

"The bot" is minigrid's BabyAIBot built on the true state at the decision,
planning only the mission's clauses not yet done (the level's instruction
verifier says which), knowing what the agent has seen so far. Its current
subgoal is the topmost non-exploratory subgoal on its stack after one replan
("go next to the red ball", "open the door", "pick up"). A copy completes it
when, with a copy of the bot told each action the copy took (replan with
action_taken, the bot's advising mode), that subgoal has left the stack, or
the mission is accomplished. The remaining path is the copied bot's own
steps from there to success, at most REMAINING_MAX (a choice that changed
nothing is taken only where no other could be ranked: it would come up again
at once, and be chosen for ever); a bot that raises
("nothing left to explore", an assertion on a state it did not expect) or
overruns its planning budget leaves that copy unranked. Where the bot cannot
plan on the true state at all, the skill in force is kept (counted).

A strong reference for what p or RL could reach with this library, not a
proof: if the oracle cannot beat BC, choosing skills better cannot help.
Over fixed action macros in place of the skills (`macros`: the commonest
action sequences of q's segments in the demonstrations, each played blind for
its own length), the same look-ahead says how much of the ceiling is the
look-ahead's and not the library's.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import torch

from ..agent.hierarchy import Macros
from ..envs import Episode
from ..envs.events import EventWatch
from ..envs.expert import ExpertOverBudget, bound_bot, unbound_bot

REMAINING_MAX = 256  # bot steps a remaining path is followed for before it counts as too far
BOT_BUDGET = 200_000  # grid cells one decision's bot (and each copy of it) may expand


def _bot_errors() -> tuple:
    """What minigrid's bot raises on a state it cannot plan from (its assertions, a box the agent opened,
    lookups that fail), and our bound on its work: such a bot is no guide there, and nothing more."""
    from minigrid.utils.baby_ai_bot import DisappearedBoxError

    return (AssertionError, DisappearedBoxError, ExpertOverBudget, ValueError, IndexError, KeyError, TypeError,
            AttributeError)


@dataclass
class OracleEpisode:
    level: str
    seed: int
    success: bool
    steps: int
    mission: str = ""
    skills: list[int] = field(default_factory=list)  # k_t per step
    actions: list[int] = field(default_factory=list)  # a_t per step
    decisions: int = 0
    completed: int = 0  # decisions where some skill completed the bot's subgoal
    ranked: int = 0  # decisions settled by the remaining path
    blind: int = 0  # decisions where the bot could not plan on the true state: the skill in force kept
    still: int = 0  # ranked decisions where only a choice that changed nothing could be ranked
    truncated: bool = False  # the level's step limit ended it


def _pending(bot, instr) -> None:
    """Push onto the bot's stack the subgoals of the clauses of `instr` not yet done, in the bot's own order
    (minigrid's BabyAIBot._process_instr, which plans the whole mission)."""
    from minigrid.envs.babyai.core.verifier import AfterInstr, AndInstr, BeforeInstr, PutNextInstr
    from minigrid.utils.baby_ai_bot import DropSubgoal, GoNextToSubgoal

    if isinstance(instr, (BeforeInstr, AndInstr)):  # a then b: b is pushed first
        for part, done in ((instr.instr_b, instr.b_done), (instr.instr_a, instr.a_done)):
            if done != "success":
                _pending(bot, part)
    elif isinstance(instr, AfterInstr):  # a after b
        for part, done in ((instr.instr_a, instr.a_done), (instr.instr_b, instr.b_done)):
            if done != "success":
                _pending(bot, part)
    elif isinstance(instr, PutNextInstr) and any(o is bot.mission.unwrapped.carrying for o in instr.desc_move.obj_set):
        bot.stack += [DropSubgoal(bot), GoNextToSubgoal(bot, instr.desc_fixed, reason="PutNext")]  # half done
    else:
        bot._process_instr(instr)


def planning_bot(env, seen: np.ndarray):
    """A BabyAIBot on `env`'s current state that plans the clauses not yet done, with `seen` (W, H) as what
    it has seen; an object carried that the plan has no use for is put down first."""
    from minigrid.utils.baby_ai_bot import DropSubgoal, GoNextToSubgoal

    from ..envs.bot import Bot

    u = env.unwrapped
    bot = Bot(env)
    bot.stack = []
    _pending(bot, u.instrs)
    bot.vis_mask |= seen
    bound_bot(bot, bot.bfs_step_counter + BOT_BUDGET)
    if u.carrying is not None and not any(isinstance(s, DropSubgoal) for s in bot.stack[-2:]):
        bot.stack += [DropSubgoal(bot), GoNextToSubgoal(bot, bot._find_drop_pos())]
    return bot


def current_subgoal(bot):
    """The topmost non-exploratory subgoal after one replan, or None (nothing left: the bot would say done)."""
    bot.replan()
    for subgoal in reversed(bot.stack):
        if not subgoal.is_exploratory():  # ExploreSubgoal and GoNextTo(reason="Explore") both are
            return subgoal
    return None


def _copy(episode: Episode, bot, target):
    """A deep copy of the episode's env, with a copy of the bot that plans on it (bounded as the original) and
    that copy's own `target` subgoal."""
    unbound_bot(bot)
    env, twin, twin_target = copy.deepcopy((episode.env, bot, target))
    bound_bot(bot, bot.bfs_step_counter + BOT_BUDGET)
    bound_bot(twin, twin.bfs_step_counter + BOT_BUDGET)
    clone = copy.copy(episode)
    clone.env = env
    return clone, twin, twin_target


def _state(env) -> bytes:
    """What a choice can change: the grid (doors, objects), where the agent is and faces, what it holds."""
    u = env.unwrapped
    held = u.carrying.encode() if u.carrying is not None else (0, 0, 0)
    return u.grid.encode().tobytes() + bytes([*map(int, u.agent_pos), int(u.agent_dir), *held])


def remaining_paths(copies: dict, limit: int = REMAINING_MAX) -> dict:
    """{j: n} for the copies whose bots reach success soonest, in n <= `limit` of their own steps (each bot
    drives its copy's env); {} where none does. `copies` is {j: (episode, bot)}.

    The bots are stepped in lockstep, one step each a round, and the race ends at the round where the first
    reaches success: the others' paths are longer, and need not be followed further (ties all come back). A
    copy whose bot cannot plan, or whose episode ends without success, drops out."""
    alive = dict(copies)
    for n in range(limit):
        winners = {}
        for j, (episode, bot) in list(alive.items()):
            try:
                step = episode.step(int(bot.replan()))
            except _bot_errors():
                del alive[j]
                continue
            if step.terminated and step.reward > 0:
                winners[j] = n + 1
            elif step.done:
                del alive[j]
        if winners or not alive:
            return winners
    return {}


class Oracle:
    """Episodes of a checkpoint's pi under the look-ahead oracle, one at a time."""

    def __init__(self, ckpt, horizon: int, max_steps: int | None = None, macros=None):
        """`macros` (action sequences) replace the kept skills and pi with fixed macros (agent.Macros)."""
        self.ckpt, self.H, self.max_steps = ckpt, int(horizon), max_steps
        if macros:
            self.kept = list(range(len(macros)))
            self.low, self.look = Macros(macros, 1), Macros(macros, len(macros))
        else:
            self.kept = list(ckpt.kept)
            self.low, self.look = ckpt.low_level(1, greedy=True), ckpt.low_level(len(self.kept), greedy=True)
        # the steps a choice runs for before the next decision (an event ends it sooner): H, or a macro's length
        self.span = {k: min(self.H, len(macros[k])) if macros else self.H for k in self.kept}

    def _decide(self, episode: Episode, seen: np.ndarray, k_now: int, ep: OracleEpisode) -> int:
        ep.decisions += 1
        try:
            bot = planning_bot(episode.env, seen)
            target = current_subgoal(bot)
        except _bot_errors():
            ep.blind += 1
            return k_now
        n = len(self.kept)
        before = _state(episode.env)
        copies = [_copy(episode, bot, target) for _ in range(n)]
        self.look.branch(self.low, n)
        watches = [EventWatch(c.env) for c, _, _ in copies]
        done_at: list[int | None] = [None] * n  # step at which copy j completed the subgoal
        alive = [True] * n  # still running (no event, not past H, episode not over)
        bots_ok = [True] * n
        ks = torch.tensor(self.kept)
        for h in range(self.H):
            images = np.stack([c.last.image for c, _, _ in copies])
            actions, _ = self.look.step(images, [c.last.direction for c, _, _ in copies], ks,
                                        torch.full((n,), h == 0))
            for j, (c, twin, mine) in enumerate(copies):
                if not alive[j]:
                    continue
                a = int(actions[j])
                step = c.step(a)
                event = watches[j].step(a)
                if bots_ok[j]:
                    try:
                        twin.replan(a)
                    except _bot_errors():
                        bots_ok[j] = False
                gone = mine is not None and bots_ok[j] and not any(s is mine for s in twin.stack)
                if (step.terminated and step.reward > 0) or gone:
                    done_at[j] = h + 1
                if done_at[j] is not None or event or step.done or h + 1 >= self.span[self.kept[j]]:
                    alive[j] = False
            if any(d is not None for d in done_at) or not any(alive):
                break
        unchanged = [_state(c.env) == before for c, _, _ in copies]
        finished = [j for j in range(n) if done_at[j] is not None]
        if finished:
            ep.completed += 1
            return self.kept[min(finished, key=lambda j: (done_at[j], j))]
        # The shortest remaining path, raced (remaining_paths; a tie goes to the earlier skill). A choice that
        # changed nothing (a drop with empty hands, a turn there and back) would leave the same decision to
        # take again, and be chosen for ever: those are ranked only if no other choice is.
        for still in (False, True):
            paths = remaining_paths({j: copies[j][:2] for j in range(n)
                                     if unchanged[j] == still and bots_ok[j] and not copies[j][0].last.done})
            if paths:
                ep.ranked += 1
                ep.still += still  # only a choice that changed nothing could be ranked
                return self.kept[min(paths, key=lambda j: (paths[j], j))]
        ep.blind += 1
        return k_now

    @torch.no_grad()
    def episode(self, level: str, seed: int) -> OracleEpisode:
        episode = Episode(level, self.max_steps)
        try:
            first = episode.reset(seed)
            self.low.reset(0, self.ckpt.goals(first.mission), seed)
            for j in range(len(self.kept)):
                self.look.reset(j, self.ckpt.goals(first.mission), seed)
            from ..envs.bot import Bot

            seer = Bot(episode.env)  # only its map of what the agent has seen (vis_mask) is used
            ep = OracleEpisode(level, seed, False, 0, first.mission)
            watch, k, ran, step = EventWatch(episode.env), self.kept[0], 0, first
            due = True
            while not step.done:
                seer._process_obs()  # the bot's own update of what is seen from here
                if due:
                    k, ran, due = self._decide(episode, seer.vis_mask, k, ep), 0, False
                    begins = True
                else:
                    begins = False
                a, _ = self.low.step(step.image[None], [step.direction], torch.tensor([k]), torch.tensor([begins]))
                a = int(a[0])
                step = episode.step(a)
                ep.skills.append(k)
                ep.actions.append(a)
                ran += 1
                due = bool(watch.step(a)) or ran >= self.span[k]
            ep.success, ep.steps, ep.truncated = bool(step.terminated and step.reward > 0), step.step, step.truncated
            return ep
        finally:
            episode.close()

