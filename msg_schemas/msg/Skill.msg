# The high-level policy's choice for one step, from skill_node.

builtin_interfaces/Time stamp

# The observation this choice was made on.
uint32 episode_id
uint32 step
# The run of the observation this answers (Observation.run_id).
string run_id

# The model that chose it: the first 16 hex digits of the sha256 of its checkpoint file.
string model

# The skill k_t in force for this step, and beta_t: 1 if a new skill was
# chosen at this step (the previous one terminated).
uint16 skill
bool beta

# The distributions the choice was drawn from: p(k_t | .) over the K skills,
# and p(beta_t = 1 | .).
float32[] skill_probs
float32 beta_prob

# True when skill_node cannot choose for this episode: restarted in its middle, it did not see it begin
# (p needs the episode from step 0). policy_node answers the step with a contract.CANNOT_JOIN action and
# the bridge ends the episode at once; skill and beta mean nothing then.
bool cannot_join
