# @package _global_
# Seed 003, fig. 9: per-agent reward as the number of agents (and landmarks) grows.
hydra:
  sweeper:
    params:
      env.n_agents: 3,5,7
      seed: 0,1,2
