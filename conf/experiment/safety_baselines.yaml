# @package _global_
# The safety layer against the Lagrangian baseline, and both together, on navigation
# (issue: costs measured against a safety researcher's baselines). The grid is
# algo × safety: MADDPG, Safe-MADDPG (safety=layer), MADDPG-Lagrangian and the layer
# with the Lagrangian (its default cost limit; algo.cost_limit=... for another). Reward shaping is env.collision_penalty swept beside it, e.g.
#   python -m torchrl_safe_marl.train -m env.collision_penalty=5,20 seed=0,1,2
# benchmarks/safety_baselines.py runs the full study (two cost limits, two penalties,
# navigation, obstacles and uav) and prints its table.
defaults:
  - override /env: navigation
env:
  spawn_apart: true          # every episode starts safe
hydra:
  sweeper:
    params:
      algo: maddpg,maddpg_lagrangian
      safety: 'off,layer'
      seed: 0,1,2
