# @package _global_
# Seed 003: 2×64 against 2×128 actor and critic networks.
critic:
  num_cells: ${algo.num_cells}
hydra:
  sweeper:
    params:
      algo.num_cells: '[64,64],[128,128]'
      seed: 0,1,2
