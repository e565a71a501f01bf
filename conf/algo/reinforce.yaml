# @package _global_
# Single-agent policy gradient: REINFORCE with a learned state-value baseline (TorchRL
# ReinforceLoss); every agent learns from its own observation and reward, the others
# being part of its environment. On-policy: a round collects whole episodes with the
# stochastic policy (collector.frames_per_batch a multiple of env.num_envs ×
# env.max_steps) and takes one gradient step on them; there is no replay buffer
# (buffer.* and train.* are unused) and no exploration noise (the policy samples).
defaults:
  - optional /schema@algo: algo_reinforce
  - override /critic: independent   # the baseline V(o_i): critic.num_cells, critic.share_params
  - override /exploration: none
  - _self_

algo:
  name: reinforce
  gamma: 0.95                # discount
  lmbda: 1.0                 # GAE λ; 1: the discounted return minus the baseline (REINFORCE)
  normalize_advantage: true  # advantages scaled to mean 0, std 1 over each batch
  loss_critic_type: l2       # baseline regression loss: l2 | smooth_l1 | l1
  lr_actor: 0.003            # Adam learning rate of the policy
  lr_critic: 0.01            # Adam learning rate of the baseline
  max_grad_norm: 1.0         # gradient clipping of each network
  share_params: true         # one policy for all agents (homogeneous teams)
  num_cells: [128, 128]      # policy hidden layers
  init_scale: 0.5            # initial σ of the truncated-normal policy (learned, state-independent)

collector:
  frames_per_batch: 2500     # env.num_envs × env.max_steps × 2: two episodes of every world per gradient step
  init_random_frames: 0      # no random warm-up: the data must come from the policy
