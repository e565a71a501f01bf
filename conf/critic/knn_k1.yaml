# The K-nearest-neighbour critic with K = 1 (seed 003, fig. 10, of N = 3).
defaults:
  - knn
  - _self_
k: 1
