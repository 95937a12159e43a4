"""LAST, its ablations and the baselines as configurations of the same modules.

Every method trains the same three networks (models/transformers.py) with the
same terms (objective.py); a Method only says which terms and inputs apply.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace


@dataclass(frozen=True)
class Method:
    name: str
    skills: bool = True  # False: plain behaviour cloning, pi(a | o, G)
    variational: bool = True  # False (LISA): the LLM's segments are the skills (vector-quantised), no KL
    initial_segmentation: bool = True  # False: beta_bar = 1 everywhere, a boundary may fall anywhere
    language_g: bool = True  # q sees the annotations g
    constraint: bool = True  # Eq. 4: a boundary only where beta_bar_t = 1
    compression: str | None = "mdl"  # "mdl" (Sec. 4.3), "love" (LOVE's L_CL) or None
    segmentation: str = "rules"  # the stored initial segmentation to train from

    def to_dict(self) -> dict:
        return asdict(self)


METHODS = {m.name: m for m in [
    Method("last"),
    Method("last-no-mdl", compression=None),
    Method("bc", skills=False, variational=False, compression=None),
    Method("love", compression="love", initial_segmentation=False, language_g=False),
    Method("lisa", variational=False, compression=None),
    Method("last-no-initial-segmentation", initial_segmentation=False, language_g=False),
    Method("last-no-g", language_g=False),
    Method("last-no-constraint", constraint=False),
    Method("last-expert-subgoals", segmentation="expert"),
]}


def get(name: str, **overrides) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    return replace(METHODS[name], **overrides)
