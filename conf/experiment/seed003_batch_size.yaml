# @package _global_
# Seed 003, fig. 5: does a larger training batch help (same number of updates)?
hydra:
  sweeper:
    params:
      buffer.batch_size: 1250,6250,25600
      seed: 0,1,2
