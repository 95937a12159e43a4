"""Encoders and the three transformers of LAST (ROS-free)."""

from .transformers import CausalEncoder, ModelConfig, Policy, VariationalEncoder

__all__ = ["CausalEncoder", "ModelConfig", "Policy", "VariationalEncoder"]
