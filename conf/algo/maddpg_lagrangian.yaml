# MADDPG-Lagrangian: a cost critic beside the reward critic, actors on -Q + λ·Q_c,
# λ >= 0 moved toward the episode cost limit after every collected batch.
defaults:
  - maddpg
  - override /schema@_here_: algo_maddpg_lagrangian
  - _self_
name: maddpg_lagrangian
cost_limit: 1.0            # d: the bound on the episode cost return (the group's total cost)
lagrangian:
  rule: dual_ascent        # dual_ascent: λ += lr·(J_c - d) | pid: Stooke et al. 2020
  initial_value: 0.0       # λ at the start
  lr: 0.05                 # dual step size (dual_ascent)
  kp: 0.1                  # PID gains (pid)
  ki: 0.01
  kd: 0.01
  ema_alpha: 0.95          # smoothing of the PID's error and cost (pid)
  d_delay: 10              # updates between the costs whose rise is the D term (pid)
  max_value: 100.0         # upper bound on λ
