# The high-level policy's termination decision for one step, from skill_node.

builtin_interfaces/Time stamp

# The observation this decision was made on.
uint32 episode_id
uint32 step
# The run of the observation this answers (Observation.run_id).
string run_id

# beta_t: 1 if the skill in force ended and a new one starts at this step
# (always 1 at step 0), and p(beta_t = 1 | .) it was drawn from.
bool beta
float32 beta_prob
