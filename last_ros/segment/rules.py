"""The offline segmenter: a careful annotator's rules, on what the LLM would see.

Input is the goal G and the actions in words, nothing from the simulator. The
actions are cut the way the prompt asks an LLM to:

- an interaction (pick up, drop, toggle, done) ends a segment: it joins the
  navigation just before it when that piece has room, else stands alone;
- navigation (turns and moves) is cut into pieces of at most 5 actions at
  natural points: a piece never splits a "turn(s) then move(s)" manoeuvre
  unless that manoeuvre alone is longer than 5;
- descriptions follow the goal: its clauses ("pick up the red ball", "put the
  grey key next to the box", "open a door", joined by "and", ", then",
  "after you") give the order of interactions, and navigation is described by
  where it is heading ("go to the red ball, step 2").

Deterministic: the same goal and actions always give the same pieces.

With `subtasks=True` the pieces are whole subtasks instead (no 5-action cap):
one per mission clause and interaction, the navigation toward each goto
target or interaction one piece, joined with the interaction it leads to. Not
what the paper's prompt asks of an LLM: a separate option, to ask whether
pieces that are subtasks make skills that are.
"""

from __future__ import annotations

import re

from ..envs import ACTION_NAMES
from .pieces import MAX_PIECE, Piece

VERSION = 1  # bump when the rules change: stored outputs name the version that made them

LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, DONE = range(len(ACTION_NAMES))
INTERACTIONS = {PICKUP, DROP, TOGGLE, DONE}
_OBJECT = re.compile(r"\b(?:the|a)\s+(?:(red|green|blue|purple|yellow|grey)\s+)?(ball|box|key|door|object)\b"
                     r"(\s+(?:in front of you|behind you|on your left|on your right))?")


def _objects(text: str) -> list[str]:
    return [" ".join(w for w in ("the", c, o) if w) + (loc or "") for c, o, loc in _OBJECT.findall(text)]


def goal_events(goal: str) -> list[tuple[str, str]]:
    """The goal as ordered (kind, object) events: kind is goto, pickup, drop or toggle."""
    # BabyAI's grammar: "A, then B" or "A after you B" at the top, "and" only inside A and B.
    goal = goal.strip().rstrip(".")
    if ", then " in goal:
        sides = goal.split(", then ", 1)
    elif " after you " in goal:
        sides = goal.split(" after you ", 1)[::-1]  # "A after you B": B happens first
    else:
        sides = [goal]
    clauses = [c for side in sides for c in side.split(" and ")]
    events = []
    for clause in clauses:
        objs = _objects(clause) or ["the object"]
        if clause.startswith("put") and len(objs) >= 2:
            events += [("pickup", objs[0]), ("drop", objs[1], objs[0])]
        elif clause.startswith("pick up"):
            events.append(("pickup", objs[0]))
        elif clause.startswith("open"):
            events.append(("toggle", objs[0]))
        elif clause.startswith("go to"):
            events.append(("goto", objs[0]))
    return events


def _manoeuvres(nav: list[int]) -> list[list[int]]:
    """Split navigation into 'turn(s) then move(s)' groups."""
    groups: list[list[int]] = []
    for a in nav:
        if groups and (a == FORWARD or groups[-1][-1] != FORWARD):
            groups[-1].append(a)
        else:
            groups.append([a])
    return groups


def _navigation_pieces(nav: list[int]) -> list[list[int]]:
    pieces: list[list[int]] = []
    open_piece = False  # may the next manoeuvre join the last piece?
    for group in _manoeuvres(nav):
        if open_piece and len(pieces[-1]) + len(group) <= MAX_PIECE:
            pieces[-1] += group  # short manoeuvres share a piece
            continue
        # A manoeuvre longer than a piece is cut in 5s; its tail stays its own piece.
        pieces += [group[i:i + MAX_PIECE] for i in range(0, len(group), MAX_PIECE)]
        open_piece = len(group) <= MAX_PIECE
    return pieces


def _interaction_words(action: int, event) -> str:
    if action == DONE:
        return "declare the task done"
    if event is None:  # not asked for by the goal: something in the way
        return {PICKUP: "pick up the object in the way", DROP: "put the object down out of the way",
                TOGGLE: "open the door on the way"}[action]
    kind, obj = event[0], event[1]
    if kind == "pickup":
        return f"pick up {obj}"
    if kind == "drop":
        return f"put {event[2]} next to {obj}"
    return f"open {obj}"


def _heading(event) -> str:
    if event is None:
        return "explore"
    if event[0] == "drop":
        return f"carry {event[2]} to {event[1]}"
    return f"go to {event[1]}"


def _assign(actions: list[int], events: list) -> dict[int, int]:
    """Which goal event each interaction fulfils, matched from the end.

    A BabyAI episode ends the moment its goal is met, so the last interactions
    are the goal's last events; earlier ones of the same kind (a key fetched
    for a door, a box moved out of the way) are not the goal's.
    """
    kinds = {PICKUP: "pickup", DROP: "drop", TOGGLE: "toggle"}
    assign, j = {}, len(events) - 1
    for t in reversed([t for t, a in enumerate(actions) if a in kinds]):
        k = next((i for i in range(j, -1, -1) if events[i][0] == kinds[actions[t]]), None)
        if k is not None:
            assign[t], j = k, k - 1
    return assign


def _shares(nav: list[int], n: int) -> list[list[int]]:
    """`nav` in min(n, len(nav)) contiguous parts of nearly equal length (subtasks: one per target)."""
    n = max(1, min(n, len(nav)))
    cuts = [round(i * len(nav) / n) for i in range(n + 1)]
    return [nav[a:b] for a, b in zip(cuts, cuts[1:])] if nav else []


def segment(goal: str, actions, subtasks: bool = False) -> list[Piece]:
    actions = [int(a) for a in actions]
    events = goal_events(goal)
    assign = _assign(actions, events)
    out: list[tuple[str, list[int]]] = []
    steps: dict[str, int] = {}
    done = -1  # index of the last goal event fulfilled

    def next_event(t):  # the next goal interaction at or after action t, if any
        return next((assign[u] for u in sorted(assign) if u >= t), None)

    t = 0
    while t < len(actions):
        end = t
        while end < len(actions) and actions[end] not in INTERACTIONS:
            end += 1
        k = next_event(t)
        upto = k if k is not None else len(events)
        # Gotos due before the next interaction were reached on the way: a share of the run each.
        targets = [e for e in events[done + 1:upto] if e[0] == "goto"]
        if k is not None:
            targets.append(events[k])
        nav = actions[t:end]
        pieces = _shares(nav, len(targets)) if subtasks else _navigation_pieces(nav)
        share = -(-len(pieces) // max(1, len(targets)))
        for i, p in enumerate(pieces):
            head = _heading(targets[min(i // share, len(targets) - 1)] if targets else None)
            steps[head] = steps.get(head, 0) + 1
            out.append((head if subtasks else f"{head}, step {steps[head]}", p))
        if end == len(actions):
            break
        action, event = actions[end], events[assign[end]] if end in assign else None
        words = _interaction_words(action, event)
        if pieces and (subtasks or len(out[-1][1]) < MAX_PIECE):  # the approach and the interaction, one piece
            head = out[-1][0].rsplit(", step ", 1)[0]
            steps[head] -= 1
            out[-1] = (words, out[-1][1] + [action])
        else:
            out.append((words, [action]))
        if end in assign:
            done = assign[end]
        t = end + 1
    return [Piece(d, tuple(a)) for d, a in out]
