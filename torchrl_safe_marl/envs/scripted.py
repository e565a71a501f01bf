"""Scripted reference controllers.

* :class:`NavigationController` (cooperative navigation): each step, agents are
  assigned to landmarks by the assignment of least total distance (all permutations
  for ``N ≤ 7``, greedy beyond), then each steers to its landmark with a PD law
  ``a = clip(k_p·(p_target − p) − k_d·v, −1, 1)``. Learning results on
  ``navigation`` are stated against it.
* :class:`TargetSeekingUAVController` (the 3-D ``uav`` scenario): every UAV points its
  thrust straight at its target. Every UAV converges and none yields, the hardest
  case for a safety layer, whose benchmark it drives.
"""

from __future__ import annotations

import itertools
import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

_MAX_EXACT_AGENTS = 7


def assign_targets(cost: torch.Tensor) -> torch.Tensor:
    """Target index of every agent minimising the summed cost, ``[B, N]``.

    Args:
        cost: agent-to-target costs ``[B, N, L]`` with ``L ≥ N``.
    """
    num_envs, n_agents, n_targets = cost.shape
    if n_agents <= _MAX_EXACT_AGENTS and n_targets == n_agents:
        perms = torch.tensor(list(itertools.permutations(range(n_targets))))  # [P, N]
        agents = torch.arange(n_agents)
        total = cost[:, agents, perms].sum(-1)  # [B, P]
        return perms[total.argmin(-1)]
    assignment = torch.full((num_envs, n_agents), -1, dtype=torch.long)
    remaining = cost.clone()
    rows = torch.arange(num_envs)
    for _ in range(n_agents):  # greedy: the globally cheapest pair first
        flat = remaining.reshape(num_envs, -1).argmin(-1)
        agent, target = flat // n_targets, flat % n_targets
        assignment[rows, agent] = target
        remaining[rows, agent, :] = float("inf")
        remaining[rows, :, target] = float("inf")
    return assignment


class NavigationController(TensorDictModuleBase):
    """Assign-and-steer policy for the ``navigation`` scenario.

    Args:
        n_landmarks: number of landmarks in the observation.
        position_gain: ``k_p``.
        velocity_gain: ``k_d``.
        group: the agents' group name.

    Examples:
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> env = ParticleEnv("navigation", num_envs=4, seed=0)
        >>> rollout = env.rollout(25, NavigationController(n_landmarks=3))
        >>> rollout["next", "agents", "reward"].shape
        torch.Size([4, 25, 3, 1])
    """

    def __init__(
        self,
        n_landmarks: int,
        position_gain: float = 4.0,
        velocity_gain: float = 1.5,
        group: str = "agents",
    ) -> None:
        super().__init__()
        self.n_landmarks = n_landmarks
        self.position_gain = position_gain
        self.velocity_gain = velocity_gain
        self.observation_key: NestedKey = (group, "observation")
        self.action_key: NestedKey = (group, "action")
        self.in_keys = [self.observation_key]
        self.out_keys = [self.action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)  # [B, N, O]
        velocity, position = obs[..., 0:2], obs[..., 2:4]
        relative = obs[..., 4 : 4 + 2 * self.n_landmarks].unflatten(-1, (self.n_landmarks, 2))
        landmarks = (
            position[..., :1, None, :] + relative[..., :1, :, :]
        )  # [B, 1, L, 2], agent 0's view
        batch_shape = obs.shape[:-2]
        flat_cost = torch.cdist(
            position.reshape(-1, *position.shape[-2:]), landmarks.reshape(-1, self.n_landmarks, 2)
        )
        assignment = assign_targets(flat_cost).reshape(*batch_shape, -1)  # [B, N]
        target = torch.gather(
            landmarks.squeeze(-3), -2, assignment.unsqueeze(-1).expand(*assignment.shape, 2)
        )  # [B, N, 2]
        action = self.position_gain * (target - position) - self.velocity_gain * velocity
        tensordict.set(self.action_key, action.clamp(-1.0, 1.0))
        return tensordict


class TargetSeekingUAVController(TensorDictModuleBase):
    """Pitch and yaw pointed at each UAV's own target (``uav`` scenario).

    Reads the UAV's position ``p`` and target ``p_target`` from the first entries of
    its observation (``[p (3), v (3), p_target (3), …]``) and writes the action that
    points the thrust along ``p_target − p``: ``a_yaw = atan2(Δy, Δx)/π``,
    ``a_pitch = atan2(Δz, ‖(Δx, Δy)‖)/(π/2)``.

    Args:
        group: the UAVs' group name.

    Examples:
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> env = ParticleEnv("uav", num_envs=4, n_agents=3, seed=0)
        >>> rollout = env.rollout(25, TargetSeekingUAVController())
        >>> bool((rollout["next", "agents", "info", "distance"][:, -1] < 0.5).float().mean() > 0.5)
        True
    """

    def __init__(self, group: str = "agents") -> None:
        super().__init__()
        self.observation_key: NestedKey = (group, "observation")
        self.action_key: NestedKey = (group, "action")
        self.in_keys = [self.observation_key]
        self.out_keys = [self.action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)  # [*, N, O]
        delta = obs[..., 6:9] - obs[..., 0:3]  # p_target − p, [*, N, 3]
        yaw = torch.atan2(delta[..., 1], delta[..., 0]) / math.pi
        pitch = torch.atan2(delta[..., 2], delta[..., :2].norm(dim=-1)) / (math.pi / 2)
        tensordict.set(self.action_key, torch.stack([pitch, yaw], dim=-1))
        return tensordict
