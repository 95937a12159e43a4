# An episode's mission as it begins, from env_bridge. Latched (transient local) for viewers and
# `ros2 topic echo`; the same text is in each of the episode's observations (Observation.mission).

builtin_interfaces/Time stamp

# The episode it begins, and its run (Observation.run_id): a recorder keeps its own run's only.
uint32 episode_id
string run_id

string level
int64 seed
string mission
