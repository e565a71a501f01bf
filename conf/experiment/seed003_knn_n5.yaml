# @package _global_
# Seed 003, fig. 10: the K-nearest-neighbour critic (K=2 of N=5) against the full critic.
env:
  n_agents: 5
hydra:
  sweeper:
    params:
      critic: centralized,knn_k2
      seed: 0,1,2
