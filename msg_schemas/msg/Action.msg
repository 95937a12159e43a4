# An action for env_bridge, from the expert or from a policy node.

builtin_interfaces/Time stamp

# The observation this action answers. env_bridge ignores (and counts) an
# action whose (episode_id, step) is not the current one.
uint32 episode_id
uint32 step
# The run of the observation this answers (Observation.run_id).
string run_id

# minigrid's action ids.
uint8 LEFT=0
uint8 RIGHT=1
uint8 FORWARD=2
uint8 PICKUP=3
uint8 DROP=4
uint8 TOGGLE=5
uint8 DONE=6
uint8 action

# Who produced it: "expert", "policy", ...
string source
# The model that chose it: the first 16 hex digits of the sha256 of its checkpoint file (policy_node);
# empty for the expert. A recording names, episode by episode, what played it.
string model
# For demonstrations, the expert's current subgoal (top of the BabyAI bot's
# stack, e.g. "GoNextTo(red ball)"); empty otherwise.
string subgoal
