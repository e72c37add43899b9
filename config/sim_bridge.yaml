# Parameters of the pymunk sim_bridge (what `demo` runs by default). rate, action_timeout, obs_noise,
# max_total_steps, frame_id, wind and goal_spread can also be changed live with `ros2 param set /sim_bridge ...`.
# Use with: sim_bridge --ros-args --params-file config/sim_bridge.yaml
/**:
  ros__parameters:
    scenario: navigation                     # navigation | joint_passage_size | joint_passage | wind_flocking | rowing
    scenario_args: "{max_steps: 100000}"     # YAML mapping of scenario kwargs; n_agents: the scenario's default
                                             # (navigation 4) or `n` of team.launch.py, which merges it in
    seed: 0
    mode: lockstep                           # lockstep: wait for every action of step t; realtime: fixed rate, hold
    rate: 20.0                               # Hz: step-rate cap (lockstep) or fixed rate (realtime)
    action_timeout: 0.5                      # s: lockstep wait before holding a silent robot's last action
    obs_noise: 0.0                           # uniform +-delta added to every observation element
    disturbance_schedule: "0:goal_spread=1.0; 420:goal_spread=0.0; 840:goal_spread=1.0"
    max_total_steps: 0                       # 0 = run until stopped
    min_observation_subscribers: 1
    frame_id: world
