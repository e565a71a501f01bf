# The safety layer with Dalal et al.'s learned constraint model (for scenarios whose
# action acts nonlinearly, such as the UAV's pitch and yaw).
defaults:
  - layer
  - _self_
model: learned
