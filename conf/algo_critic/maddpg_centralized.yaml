# @package _global_
# MADDPG with its centralized critic (a pair of choices swept together).
defaults:
  - override /algo: maddpg
  - override /critic: centralized
