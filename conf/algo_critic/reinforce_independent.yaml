# @package _global_
# Single-agent policy gradient (REINFORCE) with its own-observation value baseline.
defaults:
  - override /algo: reinforce
  - override /critic: independent
