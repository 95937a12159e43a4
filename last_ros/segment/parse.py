"""Parse an LLM's reply into pieces, never evaluating it.

Accepted forms, optionally inside a ``` fence or surrounded by prose:
- the paper's Python dict literal  {'go to the red ball, step 1': ['turn left', 'move forward'], ...}
- the same as JSON                 {"go to the red ball, step 1": ["turn left", "move forward"], ...}
- a list of pairs or of objects    [{"description": ..., "actions": [...]}, ...]
Python literals go through `ast` (literals only: no names, calls or operators);
duplicate keys, which a dict would silently merge, are an error.
"""

from __future__ import annotations

import ast
import json
import re

from ..envs import ACTION_NAMES, ACTION_WORDS
from .pieces import InvalidSegmentation, Piece

_WORDS = {}
for _i, (_name, _words) in enumerate(zip(ACTION_NAMES, ACTION_WORDS)):
    for _form in (_name, _words, _words.replace(" ", ""), _words.replace(" ", "_"), _name + "s"):
        _WORDS[_form] = _i
_WORDS.update({"forward": 2, "move forwards": 2, "go forward": 2, "pickup": 3, "toggle": 5})


def action_id(word) -> int:
    if isinstance(word, int) and not isinstance(word, bool) and 0 <= word < len(ACTION_NAMES):
        return word
    key = re.sub(r"\s+", " ", str(word)).strip().strip(".").lower()
    if key not in _WORDS:
        raise InvalidSegmentation("unknown action", f"unknown action {word!r}; the actions are: "
                                  f"{', '.join(ACTION_WORDS)}")
    return _WORDS[key]


def _fenced(text: str) -> str:
    """What a ``` fence holds (after its language word), or the text; in one pass: the regex
    ```(?:\\w+)?\\s*(.*?)``` backtracks quadratically when no fence closes (80k blanks: a minute, the GIL held)."""
    start = text.find("```")
    if start < 0:
        return text
    i = start + 3
    while i < len(text) and (text[i].isalnum() or text[i] == "_"):
        i += 1
    end = text.find("```", i)
    return text if end < 0 else text[i:end].lstrip()


def _outermost(text: str) -> str:
    text = _fenced(text)
    starts = [i for i in (text.find("{"), text.find("[")) if i >= 0]
    if not starts:
        raise InvalidSegmentation("not a dict", "the reply holds no {...} dictionary")
    start = min(starts)
    end = text.rfind("}" if text[start] == "{" else "]")
    if end < start:
        raise InvalidSegmentation("not a dict", "the reply's dictionary is not closed")
    return text[start:end + 1]


class _Object(list):
    """A JSON object or Python dict as its (key, value) pairs, duplicates kept."""


def _pairs_json(text):
    return _normalise(json.loads(text, object_pairs_hook=_Object))


def _pairs_python(text):
    try:
        node = ast.parse(text, mode="eval").body
    except SyntaxError as exc:
        raise InvalidSegmentation("not a dict", f"the reply is neither JSON nor a Python literal ({exc.msg} "
                                  f"at line {exc.lineno}); quote every description and action") from None

    def lit(n):
        if isinstance(n, ast.Dict):
            if any(k is None for k in n.keys):
                raise InvalidSegmentation("not a dict", "dict unpacking (**) is not a literal; write each piece out")
            return _Object((lit(k), lit(v)) for k, v in zip(n.keys, n.values))
        if isinstance(n, (ast.List, ast.Tuple)):
            return [lit(e) for e in n.elts]
        try:
            return ast.literal_eval(n)  # literals only: names, calls and operators are refused
        except ValueError:
            raise InvalidSegmentation("not a dict", f"not a literal: {ast.unparse(n)[:60]!r}; quote strings") from None

    return _normalise(lit(node))


def _normalise(obj) -> list[tuple[str, list]]:
    if isinstance(obj, _Object):
        keys = [k for k, _ in obj]
        if "actions" in keys:  # {"description": ..., "actions": [...]}
            d = dict(obj)
            return [(d.get("description", d.get("summary", d.get("skill", ""))), d["actions"])]
        seen, dup = set(), None  # linear: a reply of many keys must not take quadratic time
        for k in keys:
            if not isinstance(k, str):
                raise InvalidSegmentation("not a dict", f"description {k!r} is not a string")
            if k in seen:
                dup = k
                break
            seen.add(k)
        if dup is not None:
            raise InvalidSegmentation("duplicate description", f"description {dup!r} appears twice; "
                                      "make each one unique (add 'step 1', 'step 2')")
        return [(k, v) for k, v in obj]
    if isinstance(obj, list):
        out = []
        for item in obj:
            if isinstance(item, _Object):
                out.extend(_normalise(item))
            elif isinstance(item, list) and len(item) == 2 and isinstance(item[0], str):
                out.append((item[0], item[1]))
            else:
                raise InvalidSegmentation("not a dict", f"unexpected item {item!r}; expected {{description: [actions]}}")
        return out
    raise InvalidSegmentation("not a dict", f"expected {{description: [actions], ...}}, got {type(obj).__name__}")


MAX_REPLY = 1 << 18  # characters: far above any segmentation, far below what takes seconds to parse
MAX_DEPTH = 16  # brackets: a segmentation needs 3


def _depth(text: str) -> int:
    """The deepest bracket nesting, outside quotes (a linear scan, before any recursive parser)."""
    depth = deepest = 0
    quote = None
    escaped = False
    for ch in text:
        if quote:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch in "[{(":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]})":
            depth -= 1
    return deepest


def printable(text: str) -> bool:
    """Text an annotation can be: no lone surrogate (JSON's "\\ud800", which no encoder takes) and no
    control character."""
    return all(c.isprintable() or c == " " for c in text)


def parse_reply(text: str) -> list[Piece]:
    """Pieces from a reply; InvalidSegmentation (with `.kind`) if the format is not the requested one."""
    if not isinstance(text, str):
        raise InvalidSegmentation("not a dict", f"the reply is {type(text).__name__}, not text")
    if len(text) > MAX_REPLY:
        raise InvalidSegmentation("too long", f"the reply has {len(text)} characters; a segmentation needs far fewer")
    body = _outermost(text)
    if _depth(body) > MAX_DEPTH:
        raise InvalidSegmentation("not a dict", "the reply nests brackets too deeply to be a segmentation")
    try:
        pairs = _pairs_json(body)
    except json.JSONDecodeError:
        pairs = _pairs_python(body)
    pieces = []
    for desc, actions in pairs:
        if not isinstance(desc, str):
            raise InvalidSegmentation("not a dict", f"description {desc!r} is not a string")
        if not printable(desc):
            raise InvalidSegmentation("not a dict", f"description {desc!r} is not printable text")
        if isinstance(actions, str):
            actions = [a.strip() for a in actions.split(",") if a.strip()]  # not re.split: it backtracks on blanks
        if not isinstance(actions, list):
            raise InvalidSegmentation("not a dict", f"the actions of {desc!r} are not a list")
        pieces.append(Piece(desc.strip(), tuple(action_id(a) for a in actions)))
    return pieces
