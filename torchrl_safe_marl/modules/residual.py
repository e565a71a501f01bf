r"""Residual actors: a learned correction on top of the PD go-to-goal controller.

.. math::
    a_i = \mathrm{clip}\big(\pi_0(p_i, v_i, g_i) + s\,\mu_\theta(o_i),\ -1,\ 1\big),
    \qquad \pi_0 = \mathrm{clip}\big(k_p (g_i - p_i) - k_d v_i,\ -1,\ 1\big),

where :math:`\pi_0` is :func:`~torchrl_safe_marl.envs.scripted.go_to_goal_action` on the
state the env publishes (``(group, "position")``, ``"velocity"``, ``"goal"``),
:math:`\mu_\theta` the actor of :func:`~torchrl_safe_marl.modules.make_actor` (a tanh
output in :math:`[-1, 1]`) and :math:`s` the ``residual_scale``: residual policy
learning (Silver et al. 2018, arXiv 1812.06298; Johannink et al. 2019, arXiv 1812.03201),
as GCBF+ acts on top of a nominal controller. The nominal part is a function of the state
with no parameters, so the actor loss's gradient reaches :math:`\theta` only, and
parameter-space noise perturbs :math:`\theta` only.

**Zero initialisation** (``zero_init=True``, the default): the last layer of
:math:`\mu_\theta` starts at zero, so :math:`\mu_\theta(o) = \tanh(0) = 0` and the
untrained policy *is* the nominal controller (Silver et al. 2018 do the same). The
critic then first learns Q around a behaviour that already reaches the goals, and
exploration noise explores around it rather than around a random network's output,
which on a task asking for precision (a goal radius of a few agent radii) is far from
any goal. The first actor-loss gradient reaches only that last layer (the hidden
layers' gradients pass through its zero weights); once it has moved, all of
:math:`\theta` learns. Without it a fresh actor adds a random offset to the nominal.

**Scale** :math:`s` (``residual_scale``): the correction moves each action component
by at most :math:`s`. Where the nominal action saturates at the box's edge, an
:math:`s` below the box's width cannot reverse it, only soften it; the box's width
gives the correction full authority. The clip has no gradient where it is active:
there the policy regulariser on the pre-tanh output (``write_preactivation``) is what
pulls a correction pushing further out back toward zero.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_safe_marl.envs.scripted import go_to_goal_action
    >>> actor = make_residual_actor(24, 2, n_agents=8, share_params=True)
    >>> td = TensorDict(
    ...     {"agents": {"observation": torch.randn(4, 8, 24), "position": torch.randn(4, 8, 2),
    ...                 "velocity": torch.randn(4, 8, 2), "goal": torch.randn(4, 8, 2)}},
    ...     batch_size=[4],
    ... )
    >>> action = actor(td)["agents", "action"]  # untrained: the nominal controller's
    >>> agents = td["agents"]
    >>> torch.equal(action, go_to_goal_action(agents["position"], agents["velocity"], agents["goal"]))
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import TensorSpec

from torchrl_safe_marl.envs.scripted import POSITION_GAIN, VELOCITY_GAIN, go_to_goal_action
from torchrl_safe_marl.modules.actors import action_bounds_from_spec, make_actor
from torchrl_safe_marl.modules.agent_mlp import AgentMLP

__all__ = ["ResidualAction", "make_residual_actor", "RESIDUAL_STATE_KEYS"]

# the state the nominal controller reads, under the group (what a stored transition must hold)
RESIDUAL_STATE_KEYS = ("position", "velocity", "goal")


class ResidualAction(nn.Module):
    r"""``clip(go_to_goal_action(p, v, g, k_p, k_d) + scale · correction, -1, 1)``, ``[*, N, D]``.

    No parameters: the gains and the scale are constants of the module.

    Args:
        position_gain (float): :math:`k_p`.
        velocity_gain (float): :math:`k_d`.
        residual_scale (float): :math:`s`, the factor of the correction in ``[-1, 1]``.

    Examples:
        >>> combine = ResidualAction(4.0, 1.5, residual_scale=1.0)
        >>> p, v, g = torch.zeros(1, 2), torch.zeros(1, 2), torch.tensor([[0.1, 1.0]])
        >>> combine(p, v, g, torch.tensor([[0.5, 0.5]]))
        tensor([[0.9000, 1.0000]])
    """

    def __init__(self, position_gain: float, velocity_gain: float, residual_scale: float) -> None:
        super().__init__()
        if not position_gain > 0:
            raise ValueError(f"position_gain must be positive, got {position_gain}")
        if not velocity_gain >= 0:
            raise ValueError(f"velocity_gain must be non-negative, got {velocity_gain}")
        if not residual_scale > 0:
            raise ValueError(f"residual_scale must be positive, got {residual_scale}")
        self.position_gain = float(position_gain)
        self.velocity_gain = float(velocity_gain)
        self.residual_scale = float(residual_scale)

    def forward(
        self,
        position: torch.Tensor,
        velocity: torch.Tensor,
        goal: torch.Tensor,
        correction: torch.Tensor,
    ) -> torch.Tensor:
        nominal = go_to_goal_action(
            position, velocity, goal, self.position_gain, self.velocity_gain
        )  # [*, N, D]
        return (nominal + self.residual_scale * correction).clamp(-1.0, 1.0)

    def extra_repr(self) -> str:
        return (
            f"position_gain={self.position_gain}, velocity_gain={self.velocity_gain}, "
            f"residual_scale={self.residual_scale}"
        )


def make_residual_actor(
    n_agent_inputs: int,
    n_agent_actions: int,
    n_agents: int,
    *,
    group: str = "agents",
    position_gain: float = POSITION_GAIN,
    velocity_gain: float = VELOCITY_GAIN,
    residual_scale: float = 1.0,
    zero_init: bool = True,
    share_params: bool = False,
    num_cells: int | Sequence[int] = (64, 64),
    activation_class: type[nn.Module] = nn.ReLU,
    layer_norm: bool = False,
    action_spec: TensorSpec | None = None,
    write_preactivation: bool = False,
    observation_key: str = "observation",
    action_key: str = "action",
    preactivation_key: str = "action_preact",
    correction_key: str = "action_correction",
    device: torch.device | str | None = None,
) -> TensorDictSequential:
    r"""The residual actor :math:`a = \mathrm{clip}(\pi_0(p, v, g) + s\,\mu_\theta(o), -1, 1)`.

    :math:`\mu_\theta` is :func:`~torchrl_safe_marl.modules.make_actor`'s actor, writing
    ``(group, correction_key)``; :class:`ResidualAction` adds it to the go-to-goal action
    of the state. The action is a force in the world's axes in ``[-1, 1]^D``, as the
    nominal controller's (the ``swarm`` scenario's ``action_format: force``).

    Args:
        n_agent_inputs (int): observation size ``O`` of one agent.
        n_agent_actions (int): action size ``D`` of one agent (the world's dimension).
        n_agents (int): number of agents ``N``.

    Keyword Args:
        group (str): the agent group of the keys. Defaults to ``"agents"``.
        position_gain, velocity_gain (float): the nominal controller's :math:`k_p`, :math:`k_d`.
            Default to the scripted controller's ``POSITION_GAIN``, ``VELOCITY_GAIN``.
        residual_scale (float): :math:`s`. Defaults to ``1.0``.
        zero_init (bool): start :math:`\mu_\theta`'s last layer at zero (module docstring).
            Defaults to ``True``.
        share_params, num_cells, activation_class, layer_norm, write_preactivation,
        observation_key, preactivation_key, device: as for
            :func:`~torchrl_safe_marl.modules.make_actor`, of :math:`\mu_\theta`.
        action_spec (TensorSpec, optional): the env's action spec; its bounds must be
            ``[-1, 1]``, those of the nominal action. Defaults to ``None``.
        action_key (str): leaf name of the action. Defaults to ``"action"``.
        correction_key (str): leaf name of :math:`\mu_\theta(o)`, an intermediate entry
            that is not written out. Defaults to ``"action_correction"``.

    Returns:
        a :class:`~tensordict.nn.TensorDictSequential` reading ``(group, observation_key)``
        and the state ``(group, "position" | "velocity" | "goal")``, writing ``(group,
        action_key)`` (and ``(group, preactivation_key)`` with ``write_preactivation``).

    Raises:
        ValueError: an action spec whose bounds are not ``[-1, 1]``; a gain or scale out of range.
    """
    _check_unit_box(action_spec)
    correction = make_actor(
        n_agent_inputs,
        n_agent_actions,
        n_agents,
        group=group,
        share_params=share_params,
        num_cells=num_cells,
        activation_class=activation_class,
        layer_norm=layer_norm,
        write_preactivation=write_preactivation,
        observation_key=observation_key,
        action_key=correction_key,
        preactivation_key=preactivation_key,
        device=device,
    )
    if zero_init:
        _zero_last_layer(correction)
    combine = ResidualAction(position_gain, velocity_gain, residual_scale)
    also_written: list[NestedKey] = [(group, preactivation_key)] if write_preactivation else []
    return _add_nominal(correction, combine, group, action_key, correction_key, also_written)


def _add_nominal(
    correction: TensorDictSequential,
    combine: ResidualAction,
    group: str,
    action_key: str,
    correction_key: str,
    also_written: list[NestedKey],
) -> TensorDictSequential:
    """The correction actor followed by ``combine`` of the state and the correction,
    writing ``(group, action_key)`` and the ``also_written`` entries of the correction."""
    module = TensorDictModule(
        combine,
        in_keys=[*[(group, name) for name in RESIDUAL_STATE_KEYS], (group, correction_key)],
        out_keys=[(group, action_key)],
    )
    selected_out_keys: list[NestedKey] = [(group, action_key), *also_written]
    return TensorDictSequential(correction, module, selected_out_keys=selected_out_keys)


def _check_unit_box(action_spec: TensorSpec | None) -> None:
    """Raise ``ValueError`` unless the spec's bounds are the nominal action's, ``[-1, 1]``."""
    if action_spec is None:
        return
    low, high = action_bounds_from_spec(action_spec)
    if not (bool((low == -1).all()) and bool((high == 1).all())):
        raise ValueError(
            "a residual actor acts on top of the go-to-goal controller, whose action is a "
            f"force in [-1, 1]^D; the action spec's bounds are [{low.min():g}, {high.max():g}]"
        )


def _zero_last_layer(actor: TensorDictSequential) -> None:
    """Set the weight and bias of the last layer of the actor's :class:`AgentMLP` to zero."""
    mlp = next(module for module in actor.modules() if isinstance(module, AgentMLP))
    last = mlp.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
