# Adaptive parameter-space noise (Plappert et al. 2017): a perturbed copy of the
# (layer-norm) actor acts; σ adapts so the action distance tracks the target.
kind: param_noise
initial_stddev: 0.2
desired_action_stddev: 0.2     # target δ of the action-space distance
adoption_coefficient: 1.01     # σ ×/÷ this each adaptation
