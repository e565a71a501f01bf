# @package _global_
# Seed 001, section 4: fixed-point control of 4 unicycle robots, shared-parameter DDPG.
defaults:
  - override /env: unicycle
  - override /algo: iddpg        # with its critic=independent
algo:
  share_params: true
hydra:
  sweeper:
    params:
      seed: 0,1,2
