"""Scripted reference controllers.

They read the state the env publishes beside the observation (:mod:`.torchrl`):
``(group, "position")``, ``(group, "velocity")`` and ``(group, "goal")`` ``[B, N, D]``
and the root ``"entity_position"`` ``[B, M, D]``, never the observation, whose layout
changes with the scenario's options (local observations, ``N``); so a controller runs
in any world of its scenario, at any ``N``.

* :class:`NavigationController` (cooperative navigation): each step, agents are
  assigned to landmarks by the assignment of least total distance (all permutations
  for ``N ≤ 7``, greedy beyond), then each steers to its landmark with the PD law
  of :func:`go_to_goal_action`. Learning results on ``navigation`` are stated
  against it.
* :class:`TargetSeekingUAVController` (the 3-D ``uav`` scenario): every UAV points its
  thrust straight at its target. Every UAV converges and none yields, the hardest
  case for a safety layer, whose benchmark it drives.
* :class:`GoToGoalController`: every agent steers to its own goal with the PD law
  ``a = clip(k_p·(goal − p) − k_d·v, −1, 1)`` (:func:`go_to_goal_action`), for
  scenarios whose action is a force in ``[-1, 1]^D`` and whose agents have goals
  (``swarm``); also the nominal controller of a residual policy.

:func:`scripted_controller` picks a scenario's controller (``evaluate``'s
``scripted`` row).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

_MAX_EXACT_AGENTS = 7
POSITION_GAIN = 4.0  # k_p of the PD law (see GoToGoalController for the choice)
VELOCITY_GAIN = 1.5  # k_d
ENTITY_POSITION_KEY = "entity_position"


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


def _state(tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
    """``tensordict[key]``, or a ``KeyError`` saying where the state comes from."""
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(
            f"{key!r} is not in the tensordict: the scripted controllers read the state "
            "the env publishes beside the observation (ParticleEnv), not the observation"
        )
    return value


def go_to_goal_action(
    position: torch.Tensor,
    velocity: torch.Tensor,
    goal: torch.Tensor,
    position_gain: float = POSITION_GAIN,
    velocity_gain: float = VELOCITY_GAIN,
) -> torch.Tensor:
    """The PD go-to-goal force action ``clip(k_p·(goal − p) − k_d·v, −1, 1)``, ``[*, N, D]``.

    Args:
        position: ``p`` ``[*, N, D]``.
        velocity: ``v`` ``[*, N, D]``.
        goal: each agent's goal ``[*, N, D]``.
        position_gain: ``k_p``.
        velocity_gain: ``k_d``.

    Examples:
        >>> p, v = torch.zeros(1, 2), torch.tensor([[0.5, 0.0]])
        >>> go_to_goal_action(p, v, torch.tensor([[0.1, 1.0]]))
        tensor([[-0.3500,  1.0000]])
    """
    return (position_gain * (goal - position) - velocity_gain * velocity).clamp(-1.0, 1.0)


class NavigationController(TensorDictModuleBase):
    """Assign-and-steer policy for the ``navigation`` scenario.

    Reads the agents' ``position`` and ``velocity`` and the landmarks, the first
    ``n_landmarks`` rows of ``"entity_position"``.

    Args:
        n_landmarks: number of landmarks.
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
        position_gain: float = POSITION_GAIN,
        velocity_gain: float = VELOCITY_GAIN,
        group: str = "agents",
    ) -> None:
        super().__init__()
        self.n_landmarks = n_landmarks
        self.position_gain = position_gain
        self.velocity_gain = velocity_gain
        self.position_key: NestedKey = (group, "position")
        self.velocity_key: NestedKey = (group, "velocity")
        self.entity_position_key: NestedKey = ENTITY_POSITION_KEY
        self.action_key: NestedKey = (group, "action")
        self.in_keys = [self.position_key, self.velocity_key, self.entity_position_key]
        self.out_keys = [self.action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        position = _state(tensordict, self.position_key)  # [*, N, D]
        velocity = _state(tensordict, self.velocity_key)  # [*, N, D]
        entities = _state(tensordict, self.entity_position_key)  # [*, M, D]
        landmarks = entities[..., : self.n_landmarks, :]  # [*, L, D]
        batch_shape, (n_agents, dim) = position.shape[:-2], position.shape[-2:]
        flat_cost = torch.cdist(
            position.reshape(-1, n_agents, dim), landmarks.reshape(-1, self.n_landmarks, dim)
        )  # [B', N, L]
        assignment = assign_targets(flat_cost).reshape(*batch_shape, n_agents)  # [*, N]
        target = torch.gather(
            landmarks, -2, assignment.unsqueeze(-1).expand(*assignment.shape, dim)
        )  # [*, N, D]
        action = go_to_goal_action(
            position, velocity, target, self.position_gain, self.velocity_gain
        )
        tensordict.set(self.action_key, action)
        return tensordict


class TargetSeekingUAVController(TensorDictModuleBase):
    """Pitch and yaw pointed at each UAV's own target (``uav`` scenario).

    Reads each UAV's ``position`` ``p`` and ``goal`` (its target) ``p_target`` and
    writes the action that points the thrust along ``p_target − p``:
    ``a_yaw = atan2(Δy, Δx)/π``, ``a_pitch = atan2(Δz, ‖(Δx, Δy)‖)/(π/2)``.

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
        self.position_key: NestedKey = (group, "position")
        self.goal_key: NestedKey = (group, "goal")
        self.action_key: NestedKey = (group, "action")
        self.in_keys = [self.position_key, self.goal_key]
        self.out_keys = [self.action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        position = _state(tensordict, self.position_key)  # [*, N, 3]
        delta = _state(tensordict, self.goal_key) - position  # p_target − p, [*, N, 3]
        yaw = torch.atan2(delta[..., 1], delta[..., 0]) / math.pi
        pitch = torch.atan2(delta[..., 2], delta[..., :2].norm(dim=-1)) / (math.pi / 2)
        tensordict.set(self.action_key, torch.stack([pitch, yaw], dim=-1))
        return tensordict


class GoToGoalController(TensorDictModuleBase):
    """Every agent steers to its own goal: ``a = clip(k_p·(goal − p) − k_d·v, −1, 1)``.

    For scenarios whose action is a force ``accel·a`` with ``a ∈ [-1, 1]^D`` (2-D or
    3-D) and whose agents have goals (``(group, "goal")``); reads ``position``,
    ``velocity`` and ``goal`` and computes :func:`go_to_goal_action`.

    The default gains are those of :class:`NavigationController`. Near the goal the
    clip is inactive, and one step of the world (:meth:`.World.step`: position with
    the old velocity, then damping, then the force) maps the error ``e = goal − p``
    and ``v`` linearly::

        e ← e − v·dt ;  v ← (1 − damping − accel·dt·k_d)·v + accel·dt·k_p·e

    This map's eigenvalues are real and positive, so that ``e`` decays without
    changing sign (no overshoot, no oscillation), when
    ``damping + accel·dt·k_d ≥ 2·dt·√(accel·k_p)``. mpe2's world (``dt`` 0.1,
    damping 0.25 per step, ``accel`` 5) meets it with these gains, and a smaller
    ``dt`` meets it with more margin, since the damping is per step and does not
    shrink with ``dt`` while the right side does (a world of other damping or
    ``accel`` checks the same inequality). Far from the goal the action
    saturates, the agent moves at up to ``accel·dt/damping`` per axis, and the
    brake starts where ``k_p·e = 1 + k_d·v``: early enough that an agent starting at
    rest arrives in the linear regime (``tests/test_scripted.py`` simulates both
    ``dt``). A higher ``k_p`` at the same ``k_d`` would arrive sooner but break the
    condition, at the largest ``dt`` first.

    Args:
        position_gain: ``k_p``.
        velocity_gain: ``k_d``.
        group: the agents' group name.

    Examples:
        >>> from tensordict import TensorDict
        >>> state = {"position": torch.zeros(4, 3, 2), "velocity": torch.zeros(4, 3, 2),
        ...          "goal": torch.ones(4, 3, 2)}
        >>> td = GoToGoalController()(TensorDict({"agents": state}, [4]))
        >>> td["agents", "action"][0, 0]
        tensor([1., 1.])
    """

    def __init__(
        self,
        position_gain: float = POSITION_GAIN,
        velocity_gain: float = VELOCITY_GAIN,
        group: str = "agents",
    ) -> None:
        super().__init__()
        self.position_gain = position_gain
        self.velocity_gain = velocity_gain
        self.position_key: NestedKey = (group, "position")
        self.velocity_key: NestedKey = (group, "velocity")
        self.goal_key: NestedKey = (group, "goal")
        self.action_key: NestedKey = (group, "action")
        self.in_keys = [self.position_key, self.velocity_key, self.goal_key]
        self.out_keys = [self.action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = go_to_goal_action(
            _state(tensordict, self.position_key),  # [*, N, D]
            _state(tensordict, self.velocity_key),
            _state(tensordict, self.goal_key),
            self.position_gain,
            self.velocity_gain,
        )
        tensordict.set(self.action_key, action)
        return tensordict


def scripted_controller(
    scenario: str, env_cfg: Mapping[str, Any], group: str = "agents"
) -> TensorDictModuleBase | None:
    """The scripted reference controller of ``scenario``, or ``None`` where it has none.

    ``navigation``: :class:`NavigationController` (``env_cfg``'s ``n_landmarks``, by
    default ``n_agents``); ``uav``: :class:`TargetSeekingUAVController`; ``swarm``:
    :class:`GoToGoalController`. The force controllers need the force action
    (``env_cfg.action_format``, ``force`` when absent): none for ``mpe``'s.

    Args:
        scenario: the scenario's name.
        env_cfg: the env's config (``conf/env/*.yaml``).
        group: the agents' group name.

    Examples:
        >>> scripted_controller("navigation", {"n_agents": 4}).n_landmarks
        4
        >>> scripted_controller("tag", {"n_agents": 4}) is None
        True
    """
    force_action = env_cfg.get("action_format", "force") == "force"
    if scenario == "navigation" and force_action:
        n_landmarks = env_cfg.get("n_landmarks") or env_cfg["n_agents"]
        return NavigationController(n_landmarks, group=group)
    if scenario == "uav":
        return TargetSeekingUAVController(group=group)
    if scenario == "swarm" and force_action:
        return GoToGoalController(group=group)
    return None
