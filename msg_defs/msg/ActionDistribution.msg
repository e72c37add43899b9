# One policy's diagonal Gaussian action distribution on one observation.
# Used inside PolicyEvaluation; the pair (observed_agent_id, observation_step) names the observation.

# Robot whose observation the policy was evaluated on (may be the policy's own robot or a teammate).
string observed_agent_id
# Observation.step of that observation.
uint64 observation_step
# Mean of the Gaussian per action dimension, in action units.
float32[] mean
# Standard deviation per action dimension, in action units (>= 0; 0 = deterministic).
float32[] std
