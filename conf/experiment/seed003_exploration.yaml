# @package _global_
# Seed 003, fig. 6 and 8: action noise (Gaussian, OU) against parameter-space noise.
#   python -m torchrl_safe_marl.train -m +experiment=seed003_exploration
hydra:
  sweeper:
    params:
      exploration: gaussian,ou,param_noise
      seed: 0,1,2
