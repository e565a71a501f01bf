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
  margin: 0.05               # the deployment table's margin (benchmarks/swarm_scaling.py --layer-margin)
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
