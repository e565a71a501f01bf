# The safety layer with Dalal et al.'s learned constraint model g(o; w), fitted first
# (for scenarios without an analytic model, such as the unicycle; on the UAV see
# safety.pretrain.action_input and partner_observation).
defaults:
  - layer
  - _self_
model: learned
