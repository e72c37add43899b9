# Policy `agent_id` evaluated on the observations it received (its own and its teammates'), one batched pass.
# Published by each policy node on /<agent_id>/policy_evaluation; the monitor joins these across policies.

# header.stamp: time of the forward pass.
std_msgs/Header header
# Robot whose policy produced these distributions.
string agent_id
# One entry per evaluated observation.
ActionDistribution[] distributions
