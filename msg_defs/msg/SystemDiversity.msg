# The SND monitor's report over one window of synchronised samples; published on /snd.
# A sample is one observation (observed_agent_id, observation_step) on which every policy in agent_ids reported.

# header.stamp: time the report was computed.
std_msgs/Header header
# Smallest and largest observation step whose samples the window covers (inclusive).
uint64 first_step
# (see first_step)
uint64 last_step
# System Neural Diversity: mean behavioural distance over unique agent pairs (paper Eq. SND), in action units.
float64 snd
# Hierarchic Social Entropy of the same distance matrix (bits x action units; see hse_clustering).
float64 hse
# Distance between two policies' distributions used for d(i,j): wasserstein (default), hellinger, ...
string metric
# HSE clustering rule: single, complete or reference.
string hse_clustering
# Agents (policies) the matrix is over, in row/column order.
string[] agent_ids
# Behavioural distance matrix d(i,j), row-major, n x n with n = len(agent_ids); symmetric, zero diagonal.
float64[] distance_matrix
# Per-agent share of the system diversity (row sums normalised to sum to 1), same order as agent_ids.
float64[] contributions
# Number of complete samples (observations) in the window.
uint32 samples
# Window length parameter, in observation steps.
uint32 window_steps
