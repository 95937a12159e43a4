# One environment step, published by env_bridge. Self-describing: a consumer
# needs no other topic to act on it or to record it.

builtin_interfaces/Time stamp

# Episode counter of the publishing bridge, and the index of this step in it
# (0 for the observation after reset). An action answers (episode_id, step).
uint32 episode_id
uint32 step

# The run this belongs to: the bridge's run id, echoed by every answer, so that runs sharing a
# ROS graph never mix (a recorder keeps only its own run's messages).
string run_id

# Provenance: the gymnasium id and the seed passed to reset().
string level
int64 seed

# BabyAI symbolic partial view, 7x7 cells x (object, colour, state) indices,
# flattened from minigrid's (x, y, channel) array in C order.
uint8 GRID_SIZE=7
uint8[147] image
# Agent direction: 0 right, 1 down, 2 left, 3 up.
uint8 direction
# The action the bridge applied to reach this step: what the environment
# executed, and the high-level policy's a_t-1. -1 at step 0.
int8 last_action
# The goal G.
string mission

# Reward for the action that led here, and the episode flags after it.
float32 reward
bool terminated
bool truncated
