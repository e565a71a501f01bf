# @package _global_
# Independent DDPG learners with their own-observation critics.
defaults:
  - override /algo: iddpg
  - override /critic: independent
