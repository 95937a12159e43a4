"""The expert backend: the BabyAI bot's recorded subgoals as segments.

The analogue of ALFRED's human annotations, for the ablation that replaces the
LLM's pieces with the expert's own decomposition. A segment is a run of
actions taken under the same subgoal; runs are not cut to 5 actions, since
the length limit is a request to the LLM, not a property of the expert.
"""

from __future__ import annotations

import re

from .pieces import Piece

_WORDS = {"GoNextTo": "go next to", "Open": "open the door", "Close": "close the door", "Pickup": "pick up",
          "Drop": "drop", "Explore": "explore"}


def describe(subgoal: str) -> str:
    """'GoNextTo(red ball)' -> 'go next to the red ball'; 'GoNextTo(3, 4)' -> 'go next to cell 3, 4'."""
    m = re.fullmatch(r"(\w+)(?:\((.*)\))?", subgoal)
    if not m:
        return subgoal
    name, arg = m.groups()
    words = _WORDS.get(name, name.lower())
    if arg is None:
        return words
    return f"{words} cell {arg}" if re.fullmatch(r"-?\d+, -?\d+", arg) else f"{words} the {arg}"


def segment(actions, subgoals: list[str], source: str = "expert", goal: str = "") -> list[Piece]:
    """Runs of actions under one subgoal. An action the bot took with no subgoal named (an episode it
    ends in one step from where it starts: 1 in 4,100 of the default set) joins its neighbour's run, or
    where no action has one, the episode is one piece described by its mission."""
    if source != "expert" or len(subgoals) != len(actions):
        raise ValueError("the expert backend needs the bot's subgoal for every action "
                         "(demonstrations recorded with driver:=expert)")
    first = next((sg for sg in subgoals if sg), None)
    if first is None:
        return [Piece(goal, tuple(int(a) for a in actions))] if len(actions) else []
    filled, last = [], first  # each unnamed action takes the subgoal before it (the first one, at the start)
    for sg in subgoals:
        last = sg or last
        filled.append(last)
    subgoals = filled
    pieces: list[tuple[str, list[int]]] = []
    for a, sg in zip(actions, subgoals):
        if pieces and pieces[-1][0] == sg:
            pieces[-1][1].append(int(a))
        else:
            pieces.append((sg, [int(a)]))
    return [Piece(describe(sg), tuple(acts)) for sg, acts in pieces]
