# The action a robot's policy chose for one observation step; published on /<agent_id>/action.

# header.stamp: time the action was computed.
std_msgs/Header header
# Robot that acts (e.g. "agent_0").
string agent_id
# The observation step this action answers (same value as the Observation.step it was computed from).
uint64 step
# Action vector in the scenario's action units (e.g. N of force, m/s of desired velocity, normalised push).
float32[] data
