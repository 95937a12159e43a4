"""BabyAI environments, vocabulary, level lists and the expert (ROS-free)."""

from .babyai import ACTION_NAMES, ACTION_WORDS, DONE, IMAGE_SHAPE, NUM_ACTIONS, Episode, Step, UnknownLevelError, check_level, make_env
from .expert import PLANNING_BUDGET, Expert, ExpertError, ExpertFailure, ExpertOverBudget, ExpertStalled, demonstrate
from .levels import EVAL_LEVELS, EXCLUDED_LEVELS, TRAIN_LEVELS, TRAIN_SEED_START

__all__ = [
    "ACTION_NAMES", "ACTION_WORDS", "DONE", "IMAGE_SHAPE", "NUM_ACTIONS", "Episode", "Step",
    "UnknownLevelError", "check_level", "make_env", "Expert", "ExpertError", "ExpertFailure", "ExpertOverBudget", "ExpertStalled",
    "PLANNING_BUDGET", "demonstrate", "EVAL_LEVELS", "EXCLUDED_LEVELS", "TRAIN_LEVELS", "TRAIN_SEED_START",
]
