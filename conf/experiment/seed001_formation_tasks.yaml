# @package _global_
# Seed 001, tasks 1-4: navigation, with obstacles, formation, formation with
# obstacles and boundary; MADDPG against DDPG.
hydra:
  sweeper:
    params:
      env: navigation,obstacles,formation,formation_obstacles_boundary
      algo: maddpg,iddpg
      seed: 0,1,2
