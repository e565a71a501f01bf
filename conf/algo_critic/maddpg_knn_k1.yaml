# @package _global_
# MADDPG with the K-nearest-neighbour critic, K = 1 (a pair of choices swept together).
defaults:
  - override /algo: maddpg
  - override /critic: knn
critic:
  k: 1
