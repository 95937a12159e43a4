"""Which (episode, step) a node answers next, from messages that may come late, twice or out of order.

ROS-free. DDS keeps the order of one publisher's messages on one topic, but
not across topics, and a node may join (or rejoin, after a restart) in the
middle of an episode. Each node that answers observations keeps one
`Lockstep`: it acts on the steps of one episode in order, from step 0, and
counts everything else by kind. Episodes are numbered in order within a run
(a bridge's run id), so step 0 of an episode older than the one in force is a
late or forged message, not a new episode, and so is step 0 of one past the
next while the node has followed the run without a break (a driven bridge
begins every episode with its step 0, and its ids go up by one: a forged
episode 999 would otherwise take the node from the run's real episodes, every
one of which would then be older); step 0 of another run begins that run (a
node that must keep to one run filters the others out before asking).
"""

from __future__ import annotations

from collections import Counter

# What a message for (episode, step) is, seen from the step a node answers next.
CURRENT = "current"  # the step to answer now
NEW = "new"  # step 0 of another episode: a new episode begins
STALE = "stale"  # a step already answered (a duplicate, or late), or any step of an older episode
AHEAD = "ahead"  # a later step of this episode, which cannot come before this one is answered
UNSEEN = "unseen"  # a later step of an episode this node did not see begin (it joined late)
SKIPPED = "out-of-sequence"  # step 0 of an episode past the next one of the run the node follows


class Lockstep:
    def __init__(self):
        self.run: str | None = None
        self.episode: int | None = None
        self.step = 0  # the step answered next
        self.ignored = Counter()
        self.episodes = self.answers = 0

    def where(self, episode: int, step: int, run: str = "") -> str:
        if run == self.run and episode == self.episode:
            return CURRENT if step == self.step else STALE if step < self.step else AHEAD
        if run == self.run and self.episode is not None and episode < self.episode:
            return STALE
        if step == 0 and run == self.run and self.episode is not None and episode > self.episode + 1:
            return SKIPPED
        return NEW if step == 0 else UNSEEN

    def begin(self, episode: int, run: str = "") -> None:
        self.run, self.episode, self.step = run, episode, 0
        self.episodes += 1

    def forget(self) -> None:
        """Drop the episode in force (a node paused in its middle does not take it up again); the run's
        older episodes stay stale."""
        self.episode, self.step = None, 0

    def answered(self) -> None:
        self.step += 1
        self.answers += 1

    def ignore(self, kind: str, what: str = "") -> None:
        self.ignored[f"{kind} {what}".strip()] += 1

    def summary(self) -> str:
        ignored = ", ".join(f"{n} {kind}" for kind, n in sorted(self.ignored.items())) or "none"
        return f"answered {self.answers} steps of {self.episodes} episodes; ignored: {ignored}"
