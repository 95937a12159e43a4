"""Subgoal events the simulator shows: what one step of the agent did to the world (ROS-free).

A skill that commits the agent to a subtask should lead to one kind of event;
these are the events the steerability measure counts (evaluate/steer.py) and
at which the look-ahead oracle re-decides (evaluate/oracle.py):

    pick up <colour> <type>        the agent's hands went from empty to holding it
    drop <colour> <type>           from holding it to empty
    open / close <colour> door     a toggle changed the door in front
    face <colour> <type>           the cell in front came to hold an object (ball, box, key or door)
                                   it did not hold before the step

At most one event per step, in that order of precedence: picking up the
object in front changes the cell in front too, and that is a pick-up, not a
face. An event's kind drops the colour ("pick up key", "face door").
"""

from __future__ import annotations

from ..contract import ACTION_NAMES

OBJECTS = frozenset({"ball", "box", "key", "door"})
TOGGLE = ACTION_NAMES.index("toggle")


def _name(obj) -> str:
    return f"{obj.color} {obj.type}"


def event_kind(event: str) -> str:
    """"pick up red key" -> "pick up key"; "" (none) stays ""."""
    if not event:
        return ""
    words = event.split()
    return " ".join(words[:-2] + words[-1:])


class EventWatch:
    """Tells the event (or "") each step of one env causes. Call `step(action)` after every env.step."""

    def __init__(self, env):
        self.env = env.unwrapped
        self._look()

    def _look(self) -> None:
        u = self.env
        self.carrying = u.carrying
        front = u.grid.get(*u.front_pos) if 0 <= u.front_pos[0] < u.width and 0 <= u.front_pos[1] < u.height else None
        self.front = front if front is not None and front.type in OBJECTS else None
        self.door_open = front.is_open if self.front is not None and front.type == "door" else None

    def pose(self) -> tuple:
        """Where the agent is, which way it faces and what it holds: (x, y, direction, "colour type" or "")."""
        u = self.env
        return (int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir), _name(u.carrying) if u.carrying else "")

    def step(self, action: int) -> str:
        carrying, front, door_open = self.carrying, self.front, self.door_open
        self._look()
        if carrying is None and self.carrying is not None:
            return "pick up " + _name(self.carrying)
        if carrying is not None and self.carrying is None:
            return "drop " + _name(carrying)
        if action == TOGGLE and front is not None and self.front is front and door_open is not None \
                and self.door_open != door_open:
            return ("open " if self.door_open else "close ") + _name(front)
        if self.front is not None and self.front is not front:
            return "face " + _name(self.front)
        return ""
