# Safe-MADDPG (seed 000): Dalal et al.'s safety layer after the exploration noise,
#   a* = argmin ½‖a − ã‖²  s.t.  c_k(s) + g_k(o)ᵀa ≤ C_k − margin  (and the action box).
# The executed, stored and critic-evaluated action is a*.
enabled: true
model: analytic          # analytic: the env's own first-order sensitivity (constraint_jacobian)
solver: qp               # closed_form (Dalal prop. 1) | qp (all K constraints + box) | joint (pairs coupled)
soft: true               # slack ε ≥ 0 with penalty rho·‖ε‖₁: always feasible (Sheebaelhamd et al. 2021)
rho: 100.0               # slack penalty
thresholds: 0.0          # C_k: the env's constraints are safe iff c_k ≤ 0
margin: 0.02             # tighten C_k by this much against the linearization error
