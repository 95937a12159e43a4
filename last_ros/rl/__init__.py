"""Step 4: online hierarchical RL over the learned skills (ROS-free)."""

from .replay import Replay, Transitions, collate_episodes, episode_record
from .sac import HighLevelSAC

__all__ = ["HighLevelSAC", "Replay", "Transitions", "collate_episodes", "episode_record"]
