# @package _global_
# Seeds 001 and 003: MADDPG (centralized critic) against independent DDPG learners.
hydra:
  sweeper:
    params:
      +algo_critic: maddpg_centralized,iddpg_independent
      seed: 0,1,2
