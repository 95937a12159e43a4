"""last-segment's settings (step 1, the initial segmentation): which bags, which backend, under which
name; the llm backend's client settings are LLMConfig's (segment/llm.py)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..options import option
from .llm import LLMConfig
from .segmenter import BACKENDS
from .store import MAX_FALLBACK_SHARE


@dataclass
class SegmentConfig:
    bags: list[str] = option([], "bag folders, .mcap files or folders of bags", positional=True, required=True)
    backend: str = option("rules", "rules: offline, an annotator's rules on what the LLM would see (the mission "
                          "and the actions in words); llm: an OpenAI-compatible endpoint (below); expert: the runs "
                          "of actions under each of the bot's recorded subgoals", choices=BACKENDS)
    rules: str = option("pieces", "rules backend: pieces of 1-5 actions as the paper's prompt asks, or whole "
                        "subtasks, one per mission clause and interaction (stored as 'subtasks' unless --name)",
                        choices=("pieces", "subtasks"))
    name: str = option("", "name of the stored segmentation (empty: the backend's name)")
    keep_fallbacks: bool = option(False, "llm backend: leave episodes that fell back to rules as they are (by "
                                  "default a run asks again)")
    max_fallbacks: float = option(MAX_FALLBACK_SHARE, "llm backend: exit 1 when more than this share of the "
                                  "stored episodes fell back to rules (an endpoint down, a model that cannot follow "
                                  f"the format); last-train refuses such a segmentation above {MAX_FALLBACK_SHARE:g}")
    llm: LLMConfig = field(default_factory=LLMConfig)  # its own options (the llm backend's group)

    @property
    def stored_name(self) -> str:
        return self.name or ("subtasks" if self.rules == "subtasks" else self.backend)

    def check(self) -> None:
        """ValueError naming the first setting that cannot work, before any bag is read or request sent."""
        if not self.bags:
            raise ValueError("give at least one bag folder")
        if self.backend not in BACKENDS:
            raise ValueError(f"--backend {self.backend!r}: choose from {', '.join(BACKENDS)}")
        if self.rules != "pieces" and self.backend != "rules":
            raise ValueError(f"--rules {self.rules}: with --backend rules only")
        if self.backend == "llm":
            self.llm.check()
