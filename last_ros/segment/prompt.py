"""The segmentation prompt: the paper's App. B, adapted to BabyAI's actions in words."""

from __future__ import annotations

import hashlib
import json

from ..envs import ACTION_WORDS

SYSTEM = "You segment robot demonstrations into short skills. Answer with the dictionary only."

INSTRUCTIONS = """\
You are watching an agent solve tasks in a grid world. It sees the cells in front of it and can \
{actions}. For the following goal and sequence of actions taken by the agent, segment the actions into \
skills where each skill corresponds to one part of the action sequence. The answer should be a Python \
dictionary in the form of: {{"description of the first skill": [list of the actions that the agent took \
which correspond to the first skill], "description of the second skill": [...], ...}}. Quote every \
description and every action. The number of actions assigned to each skill should be at least 1 and \
must not exceed 5. Each description must be unique (add "step 1", "step 2" to repeated ones). The \
segmentation should be as reasonable and fine-grained as possible. There should not be any leftover \
actions, and concatenating the actions of the skills in order must give back the given sequence of \
actions exactly.

Example 1:

Input Goal: pick up the red ball
Input Actions: turn left, move forward, move forward, move forward, turn right, move forward, move forward, pick up

Output: {{"go to the red ball, step 1": ["turn left", "move forward", "move forward", "move forward"], \
"go to the red ball, step 2": ["turn right", "move forward", "move forward"], "pick up the red ball": ["pick up"]}}
"""

TASK = """
Goal: {goal}

Actions: {actions}
"""

RETRY = ("Your answer cannot be used: {error}. Answer again with the corrected dictionary only, "
         "for the same goal and actions.")


def messages(goal: str, actions) -> list[dict]:
    """The chat messages for one demonstration."""
    words = ", ".join(ACTION_WORDS[int(a)] for a in actions)
    listing = ", ".join(ACTION_WORDS[:-1]) + " or declare " + ACTION_WORDS[-1]
    user = INSTRUCTIONS.format(actions=listing) + TASK.format(goal=goal, actions=words)
    return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": user}]


def prompt_hash() -> str:
    """Identifies the prompt template: outputs made with another template are not mixed."""
    text = json.dumps([SYSTEM, INSTRUCTIONS, TASK, RETRY, list(ACTION_WORDS)])
    return hashlib.sha256(text.encode()).hexdigest()[:12]
