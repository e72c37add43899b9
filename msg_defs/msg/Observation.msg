# One robot's observation at one simulation/control step.
# Published by the robot (or the sim bridge) on /<agent_id>/observation.

# header.stamp: time the observation was taken (sensor or sim clock); header.frame_id: frame of any poses in data.
std_msgs/Header header
# Robot that made the observation (e.g. "agent_0"). Together with `step` it is the exact join key used by the
# monitor, so robots need no synchronised clocks.
string agent_id
# Control step counter of the team (monotonic within an episode; a jump back means a reset).
uint64 step
# Observation vector, layout defined by the scenario / policy (SI units: m, m/s, rad).
float32[] data
