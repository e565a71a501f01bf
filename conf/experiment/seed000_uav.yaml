# @package _global_
# Seed 000: 3-D multi-UAV target navigation with the seed's reward table, N=3 and 5,
# MADDPG against Safe-MADDPG (the safety layer with the analytic model: the thrust
# linearized at the proposed action; safety=learned gives Dalal's learned model).
defaults:
  - override /env: uav
env:
  constraint_margin: 0.03    # pair clearance margin beside the layer's own
hydra:
  sweeper:
    params:
      env.n_agents: 3,5
      safety: 'off,layer'
      seed: 0,1,2
