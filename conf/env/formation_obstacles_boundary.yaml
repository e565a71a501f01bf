# Formation control with obstacles inside a bounded arena (seed 001, task 4).
defaults:
  - formation
  - _self_
n_obstacles: 2
n_constraint_obstacles: 2
boundary: 1.0
