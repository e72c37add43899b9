# Parameters of the SND monitor. Use with: monitor --ros-args --params-file config/monitor.yaml
# Ranges and meanings: snd_monitor/core/pipeline.py SETTINGS (window, metric, hse_clustering, publish_every,
# publish_rate, max_report_rate, max_entries and agent_timeout can be changed live with `ros2 param set`).
/**:
  ros__parameters:
    # agents: [agent_0, agent_1]   # leave unset (or empty) to discover every */policy_evaluation topic
    window: 100                 # observation steps in the window (2 s at 50 Hz)
    metric: wasserstein         # wasserstein | hellinger | bhattacharyya | symmetric_kl | mean_l2
    hse_clustering: single      # single | complete | reference
    publish_every: 1            # report after every complete observation step ...
    publish_rate: 0.0           # ... or, if > 0, on a timer at this rate (Hz)
    max_report_rate: 200.0      # Hz cap on step-triggered reports (0 = none)
    agent_timeout: 2.0          # s without evaluations before a policy leaves the team (WARN in /diagnostics)
    max_pending_steps: 50       # an incomplete sample expires 50 steps (1 s at 50 Hz) behind the newest step
    reset_jump: 5               # a stream stepping back by more than this many steps is a simulation reset
    max_step_jump: 50           # an entry further ahead of the newest step is an outlier (future_step) unless a
                                #   second policy confirms the jump
    max_entries: 4096           # largest PolicyEvaluation (distributions) accepted; larger: too_large, not decoded
    action_dim: 0               # 0: the first evaluation fixes the team's action dimension
    discovery_period: 1.0
    diagnostics_period: 1.0
    executor: single            # single or events (never multi-threaded)
