# @package _global_
# Seed 002: chasing with 1v1, 3v1 and 5v3 pursuers v evaders; pursuers and evaders
# have opposite goals, so actors and critics are not shared.
algo:
  share_params: false
critic:
  share_params: false
hydra:
  sweeper:
    params:
      env: tag_1v1,tag_3v1,tag_5v3
      seed: 0,1,2
