# Safe-MADDPG (seed 000): Dalal et al.'s safety layer after the exploration noise,
#   a* = argmin ½‖a − ã‖²  s.t.  c_k(s) + g_k(o)ᵀa ≤ C_k − margin  (and the action box).
# The executed, stored and critic-evaluated action is a*.
enabled: true
model: analytic          # analytic: the env's own sensitivity (constraint_jacobian) | learned: g(o; w) fitted first
solver: qp               # closed_form (Dalal prop. 1) | qp (all K constraints + box) | joint (pairs coupled)
soft: true               # slack ε ≥ 0 with penalty rho·‖ε‖₁: always feasible (Sheebaelhamd et al. 2021)
rho: 100.0               # slack penalty
thresholds: 0.0          # C_k: the env's constraints are safe iff c_k ≤ 0
margin: 0.02             # tighten C_k by this much against the linearization error
pretrain:                # safety.model=learned only: Dalal step 1, random actions then a fit
  episodes: 1000         # random-action episodes (Dalal et al.: 1000)
  hidden: 10             # hidden units of each constraint's network (Dalal et al.: 10)
  epochs: 30
  batch_size: 256        # (Dalal et al.: 256)
  lr: 0.001
  load: null             # path of a saved model (constraint_model.pt of an earlier run) to skip the fit
