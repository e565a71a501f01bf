"""The arithmetic of one MADDPG gradient step in bare torch: a floor for any implementation.

``bare_gradient_step`` builds plain ``nn.Linear`` stacks of the given sizes and
returns a function doing one gradient step on fixed random tensors with no
tensordict, no module wrappers and no bookkeeping: the critic target from the target
actor and critic on the next observations, the critic's squared TD error on the
batch actions, the actor loss through the critic, one backward, gradient clipping,
two Adam steps and a soft update of the targets. Shapes are those of a shared actor
and a critic per agent on the ego-ordered joint observation-action, as in MADDPG on
cooperative navigation. Its rate is what the matrix products of the update allow on
this machine; an implementation with the same network sizes and batch cannot be
much faster, so it bounds the speed-up over a reference that is already close to it.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import torch
from torch import nn


def _mlp(in_features: int, out_features: int, num_cells: Sequence[int]) -> nn.Sequential:
    sizes = [in_features, *num_cells]
    layers: list[nn.Module] = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(sizes[-1], out_features))


def bare_gradient_step(
    n_agents: int,
    n_obs: int,
    n_act: int,
    batch_size: int,
    num_cells: Sequence[int] = (64, 64),
    *,
    gamma: float = 0.95,
    tau: float = 0.01,
    lr: float = 0.01,
    max_grad_norm: float = 0.5,
) -> Callable[[], None]:
    """Returns a function that does one bare-torch MADDPG gradient step (see module docstring)."""
    actor = _mlp(n_obs, n_act, num_cells)
    critic = _mlp(n_agents * (n_obs + n_act), 1, num_cells)
    target_actor, target_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    actor_params, critic_params = list(actor.parameters()), list(critic.parameters())
    target_params = [*target_actor.parameters(), *target_critic.parameters()]
    optimizers = [torch.optim.Adam(actor_params, lr=lr), torch.optim.Adam(critic_params, lr=lr)]
    order = torch.tensor([[i, *(j for j in range(n_agents) if j != i)] for i in range(n_agents)])
    observation = torch.randn(batch_size, n_agents, n_obs)
    next_observation = torch.randn(batch_size, n_agents, n_obs)
    action = torch.rand(batch_size, n_agents, n_act) * 2 - 1
    reward = torch.randn(batch_size, n_agents, 1)

    def joint(obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, act], -1)[:, order].flatten(-2)  # [B, N, N (O + A)]

    def step() -> None:
        with torch.no_grad():
            next_action = torch.tanh(target_actor(next_observation))
            target = reward + gamma * target_critic(joint(next_observation, next_action))
        loss_value = (critic(joint(observation, action)) - target).pow(2).mean()
        rows = joint(observation, action)
        policy_action = torch.tanh(actor(observation))
        rows = torch.cat([rows[..., :n_obs], policy_action, rows[..., n_obs + n_act :]], -1)
        q = torch.func.functional_call(
            critic, {name: p.detach() for name, p in critic.named_parameters()}, (rows,)
        )
        loss_actor = -q.mean()
        for optimizer in optimizers:
            optimizer.zero_grad()
        (loss_actor + loss_value).backward()
        for params in (actor_params, critic_params):
            torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
        for optimizer in optimizers:
            optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(target_params, [*actor_params, *critic_params], tau)

    return step
