# Chasing, 5 pursuer(s) v 3 evader(s) (seed 002 preset 5v3).
defaults:
  - tag
  - _self_
n_pursuers: 5
n_evaders: 3
