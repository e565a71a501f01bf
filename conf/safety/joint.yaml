# The safety layer with the joint solver: the two agents of a pair share its correction
# (per-agent qp projections each spend the pair's whole margin, and together overshoot
# it); the settings of the quadrotor benchmark's layer (benchmarks/quadrotor_safety.py).
defaults:
  - layer
  - _self_
solver: joint
margin: 0.1
