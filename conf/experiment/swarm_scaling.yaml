# @package _global_
# Train small, fly large (benchmarks/swarm_scaling.py): Safe-MADDPG on swarm at N = 8,
# local observations, the KNN critic and the analytic layer, acting on top of the
# go-to-goal controller (algo.residual); 3 seeds at the density it is flown at.
defaults:
  - override /env: swarm
  - override /critic: knn
  - override /safety: layer
critic:
  k: 3
safety:
  # the deployment table's layer (benchmarks/swarm_scaling.py --layer-margin, --layer-rho).
  # rho must exceed the multipliers of the hard projection (an exact penalty): a swarm
  # constraint moves by |g| = sigma*dt^2*accel/(m*damping), 0.0018 to 0.018 per unit of
  # action, so a full correction needs lambda ~ |a - a~|/|g| up to ~1,600. At the
  # default rho = 100 the layer gave up on corrections above rho*|g| (0.18 of the action
  # for a pair in near contact) and dense crowds grazed (97-99 % safe at density 8).
  rho: 10000.0
  margin: 0.01               # buffer against the linearization and the partner's own move
algo:
  residual: true
  policy_reg_coef: 0.1       # holds the correction near zero: at 1e-3 short runs drift off the goals
collector:
  total_frames: 60000
hydra:
  sweeper:
    params:
      env.density: 0.5,8
      seed: 0,1,2
