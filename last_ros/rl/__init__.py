"""Step 4: online hierarchical RL over the learned skills (ROS-free)."""

from .sac import Coefficients, HighLevelSAC, Replay, collate_episodes, episode_record

__all__ = ["Coefficients", "HighLevelSAC", "Replay", "collate_episodes", "episode_record"]
