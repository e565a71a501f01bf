# Chasing, 1 pursuer(s) v 1 evader(s) (seed 002 preset 1v1).
defaults:
  - tag
  - _self_
n_pursuers: 1
n_evaders: 1
