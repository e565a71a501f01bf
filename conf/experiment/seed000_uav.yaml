# @package _global_
# Seed 000: 3-D multi-UAV target navigation with the seed's reward table, N=3 and 5,
# MADDPG against Safe-MADDPG (the safety layer with a learned constraint model).
defaults:
  - override /env: uav
hydra:
  sweeper:
    params:
      env.n_agents: 3,5
      safety: 'off,learned'
      seed: 0,1,2
