"""Step 1, the initial segmentation (paper Sec. 4.1, App. A and B). ROS-free."""

from .llm import ChatClient, LLMConfig, LLMError
from .parse import parse_reply
from .pieces import InvalidSegmentation, Piece, beta_bar_and_g, check
from .segmenter import BACKENDS, Result, Segmenter, Summary

__all__ = ["ChatClient", "LLMConfig", "LLMError", "parse_reply", "InvalidSegmentation", "Piece",
           "beta_bar_and_g", "check", "BACKENDS", "Result", "Segmenter", "Summary"]
