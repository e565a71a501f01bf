# MADDPG (Lowe et al. 2017): decentralised actors, per-agent critics.
defaults:
  - optional /schema@_here_: algo_maddpg
  - _self_
name: maddpg
gamma: 0.95                # discount
tau: 0.01                  # target-network soft update rate (SoftUpdate)
lr_actor: 0.01             # Adam learning rate of the actors
lr_critic: 0.01            # Adam learning rate of the critics
others_actions: batch      # batch: other agents' actions from the replay batch (the paper);
                           # policy: recomputed by their current actors (TorchRL DDPGLoss)
policy_reg_coef: 0.001     # 1e-3·mean(pre-tanh action²), the reference implementation's regulariser
max_grad_norm: 0.5         # gradient clipping (reference implementation: 0.5)
share_params: true         # one actor for all agents (homogeneous teams; learns faster on navigation)
num_cells: [128, 128]      # actor hidden layers (seed 003's table 1; the MADDPG paper 2×64)
# With a safety layer (safety=layer): what a stored transition holds (process_batch).
critic_action: proposed    # the action the critic learns Q of: proposed (ã, the policy's) |
                           # executed (a* of the layer, as the seeds; the policy then leans on the layer)
correction_penalty: 0.3    # β: the stored reward is r − β‖a* − ã‖ (evaluation keeps the env's reward)
# Residual actors (modules/residual.py): act on top of the PD go-to-goal controller of the
# state, a = clip(nominal(position, velocity, goal) + residual_scale·μ(o), -1, 1); needs a
# scenario whose agents have goals and act by a force (swarm). μ starts at zero: the
# untrained policy is the nominal controller; policy_reg_coef pulls μ back toward it
# (short runs keep the nominal's precision at the goal only with a much larger one).
residual: false
residual_scale: 1.0        # the correction's reach on each action component (the box's width: full authority)
residual_gains:            # the nominal controller's gains (envs/scripted.py, go_to_goal_action)
  position: 4.0            # k_p: force per unit of distance to the goal
  velocity: 1.5            # k_d: damping force per unit of velocity
