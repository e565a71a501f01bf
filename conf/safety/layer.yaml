# Safe-MADDPG (seed 000): Dalal et al.'s safety layer after the exploration noise,
#   a* = argmin ½‖a − ã‖²  s.t.  c_k(s) + g_k(o)ᵀa ≤ C_k − margin  (and the action box).
# The executed action is a*; algo.critic_action says which one the critic learns Q of.
defaults:
  - optional /schema@_here_: safety_layer
  - _self_
enabled: true
model: analytic          # analytic: the env's own jacobian (constraint_jacobian, or on the UAV the
                         # thrust linearized at the proposal) | learned: g(o; w) fitted first
solver: qp               # closed_form (Dalal prop. 1) | qp (all K constraints + box) | joint (pairs coupled)
soft: true               # slack ε ≥ 0 with penalty rho·‖ε‖₁: always feasible (Sheebaelhamd et al. 2021)
rho: 100.0               # slack penalty
thresholds: 0.0          # C_k: the env's constraints are safe iff c_k ≤ 0
margin: 0.02             # tighten C_k by this much against the linearization error
iterations: 1            # sequential linearization: re-linearize at a* and project again this
                         # many times in all (where the action acts nonlinearly, e.g. the UAV)
pretrain:                # safety.model=learned only: Dalal step 1, episodes of the behaviour below, then
                         # a fit of c' ≈ c + g(o)ᵀ(a − a_partner), the pair model with the partner's action
  episodes: 8000         # episodes collected (Dalal et al.: 1000; the transitions near a
                         # collision, those the layer acts on, are few and noisy)
  hidden: 64             # hidden units of each constraint's network (Dalal et al.: 10, too few
                         # to read the k-th nearest partner's direction off the observation)
  epochs: 10
  batch_size: 1024       # (Dalal et al.: 256)
  lr: 0.003
  action_input: false    # g(o, a): the networks read the action too, and the layer linearizes them at
                         # the proposal (and at its iterates, safety.iterations): for actions that act
                         # nonlinearly, such as the UAV's pitch and yaw
  partner_observation: false  # each constraint's network also reads the observation of the agent the
                         # constraint couples to, so the pair's relative state is a linear function of
                         # its input (otherwise the network must pick the partner out of the observation)
  behaviour: random      # random: uniform actions (Dalal et al.) | scripted: the scenario's scripted
                         # controller (uav: every UAV flies at its target, so UAVs meet), mixed as below
  random_fraction: 0.3   # behaviour=scripted: share of agent-steps that take a uniform random action
  action_noise: 0.3      # behaviour=scripted: std of a Gaussian noise on the controller's actions
  near_weight: 1.0       # loss weight of the transitions the step can make unsafe (the others: 1)
  hold: 1                # agent steps each pretraining action is held, fitting c(s_t+H) ≈ c(s_t) + g(o_t)ᵀa_t
                         # (1: Dalal's one-step fit; 3 on PyFlyt's quadcopters, which answer a command late)
  load: null             # path of a saved model (constraint_model.pt of an earlier run) to skip the fit
