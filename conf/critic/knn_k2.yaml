# The K-nearest-neighbour critic with K = 2 (seed 003, fig. 10, of N = 5).
defaults:
  - knn
  - _self_
k: 2
