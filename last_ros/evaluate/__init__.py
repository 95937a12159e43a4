"""Step 3: zero-shot evaluation in-process or through the nodes, tables and pictures (ROS-free)."""

from .rollout import EpisodeResult, run_in_process

__all__ = ["EpisodeResult", "run_in_process"]
