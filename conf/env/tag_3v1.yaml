# Chasing, 3 pursuer(s) v 1 evader(s) (seed 002 preset 3v1).
defaults:
  - tag
  - _self_
n_pursuers: 3
n_evaders: 1
