# Parameters of every policy_node (one per robot namespace); launch/team.launch.py adds agent_id, policy, team.
# action_mode, evaluate_every, flush_period and max_batch can be changed live (`ros2 param set`).
# Use with: policy_node --ros-args -r __ns:=/agent_0 --params-file config/team.yaml -p policy:=agent_0.pt
/**:
  ros__parameters:
    action_mode: sample        # sample: draw the action from the Gaussian; mean: act with its mean
    evaluate_every: 1          # publish policy_evaluation for observation steps divisible by this
    seed: 0                    # action sampler seed
    obs_dim: 0                 # > 0: check the policy file against this observation size at startup
    flush_period: 0.05         # s: evaluate buffered teammate observations when the own stream is late
    discovery_period: 1.0      # s: look for */observation topics when team is empty
    max_batch: 256             # teammate observations buffered before a forced forward pass
    min_evaluation_subscribers: 0  # > 0: listen to observations only once policy_evaluation has this many readers
                               # (team.launch.py sets 1 for the monitor, 2 with the recorder)
    executor: single           # single or events (never multi-threaded)
