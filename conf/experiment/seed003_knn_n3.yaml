# @package _global_
# Seed 003, fig. 10: the K-nearest-neighbour critic (K=1 of N=3) against the full critic.
env:
  n_agents: 3
hydra:
  sweeper:
    params:
      critic: centralized,knn_k1
      seed: 0,1,2
