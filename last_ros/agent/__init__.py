"""The test-time hierarchy (ROS-free): checkpoint -> p and pi stepped with a KV cache under Eq. 4."""

from .hierarchy import Agent, Checkpoint, Choice, Goals, HighLevel, LowLevel, load_high_level, replay_high_level

__all__ = ["Agent", "Checkpoint", "Choice", "Goals", "HighLevel", "LowLevel", "load_high_level", "replay_high_level"]
