r"""Deterministic multi-agent actors μ_i(o_i) on a :class:`~torchrl_safe_marl.modules.AgentMLP`.

Each agent's actor is an MLP on its own observation followed by a tanh,

.. math::
    u_i = \mathrm{MLP}_{\theta_i}(o_i), \qquad
    a_i = \mathrm{low} + (\mathrm{high} - \mathrm{low}) \frac{\tanh(u_i) + 1}{2},

which is :math:`a_i = \tanh(u_i) \in [-1, 1]^A` when no action spec is given. The
agents are evaluated together by one :class:`~torchrl_safe_marl.modules.AgentMLP`, so
an actor maps ``(group, "observation")`` of shape ``[*, N, O]`` to ``(group, "action")``
of shape ``[*, N, A]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, TensorSpec
from torchrl.modules import TanhModule

from torchrl_safe_marl.modules.agent_mlp import AgentMLP

__all__ = ["make_actor", "action_bounds_from_spec"]


def action_bounds_from_spec(
    spec: TensorSpec, *, shared: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns the per-agent action bounds ``(low, high)`` of a bounded action spec.

    The spec of a batched multi-agent env has shape ``[*B, N, A]``; the bounds
    are the same in every env, so the leading batch dims are dropped and
    ``low``/``high`` have shape ``[N, A]`` (or ``[A]`` for an unbatched
    single-agent spec), ready to broadcast against any ``[*, N, A]`` action.

    Args:
        spec (TensorSpec): a bounded spec, e.g. ``env.full_action_spec["agents", "action"]``.
        shared (bool): also drop the agent dim when every agent has the same bounds,
            ``[A]`` (the shape of :class:`~torchrl_safe_marl.safety.SafetyLayer`'s
            buffers). Defaults to ``False``.

    Raises:
        ValueError: the spec is not :class:`~torchrl.data.Bounded`.

    Examples:
        >>> from torchrl.data import Bounded
        >>> low, high = action_bounds_from_spec(Bounded(0.0, 1.0, shape=(8, 3, 5)))
        >>> low.shape, high.shape
        (torch.Size([3, 5]), torch.Size([3, 5]))
        >>> action_bounds_from_spec(Bounded(0.0, 1.0, shape=(8, 3, 5)), shared=True)[0].shape
        torch.Size([5])
    """
    if not isinstance(spec, Bounded):
        raise ValueError(f"action_spec must be a Bounded spec, got {type(spec).__name__}")
    low = spec.space.low
    high = spec.space.high
    if low.ndim > 2:
        low = low.reshape(-1, *low.shape[-2:])[0]
        high = high.reshape(-1, *high.shape[-2:])[0]
    if shared and low.ndim == 2 and bool((low == low[:1]).all()) and bool((high == high[:1]).all()):
        low, high = low[0], high[0]
    return low.clone(), high.clone()


def make_actor(
    n_agent_inputs: int,
    n_agent_actions: int,
    n_agents: int,
    *,
    group: str = "agents",
    share_params: bool = False,
    num_cells: int | Sequence[int] = (64, 64),
    activation_class: type[nn.Module] = nn.ReLU,
    layer_norm: bool = False,
    action_spec: TensorSpec | None = None,
    write_preactivation: bool = False,
    observation_key: str = "observation",
    action_key: str = "action",
    preactivation_key: str = "action_preact",
    device: torch.device | str | None = None,
) -> TensorDictSequential:
    r"""Builds deterministic per-agent (or shared-parameter) actors :math:`a_i = \mu_{\theta_i}(o_i)`.

    Args:
        n_agent_inputs (int): observation size ``O`` of one agent.
        n_agent_actions (int): action size ``A`` of one agent.
        n_agents (int): number of agents ``N``.

    Keyword Args:
        group (str): the agent group of the keys. Defaults to ``"agents"``
            (TorchRL's ``PettingZooWrapper`` names the MPE group ``"agent"``).
        share_params (bool): one set of weights for all agents (homogeneous
            policies) instead of one per agent. Defaults to ``False``.
        num_cells (int or sequence of int): hidden layer sizes. Defaults to ``(64, 64)``
            (Lowe et al. 2017).
        activation_class (type): hidden activation. Defaults to :class:`~torch.nn.ReLU`.
        layer_norm (bool): a :class:`~torchrl_safe_marl.modules.AgentLayerNorm` after every
            hidden linear layer (before its activation), as parameter-space noise needs
            (Plappert et al. 2017, §3). Defaults to ``False``.
        action_spec (TensorSpec, optional): a bounded action spec; the tanh output
            is rescaled to its bounds (see :func:`action_bounds_from_spec`).
            Defaults to ``None`` (actions in ``[-1, 1]``).
        write_preactivation (bool): also write the pre-tanh output :math:`u_i` to ``(group,
            preactivation_key)``, which :class:`~torchrl_safe_marl.objectives.MADDPGLoss`'s
            policy regularizer ``policy_reg_coef * mean(u²)`` reads. Defaults to ``False``.
        observation_key (str): leaf name of the observation. Defaults to ``"observation"``.
        action_key (str): leaf name of the action. Defaults to ``"action"``.
        preactivation_key (str): leaf name of the pre-tanh output. Defaults to ``"action_preact"``.
        device (torch.device, optional): where to build the parameters.

    Returns:
        a :class:`~tensordict.nn.TensorDictSequential` reading ``(group, observation_key)``,
        writing ``(group, action_key)`` (and ``(group, preactivation_key)``, if asked).

    Examples:
        >>> from tensordict import TensorDict
        >>> actor = make_actor(18, 5, n_agents=3, layer_norm=True, write_preactivation=True)
        >>> td = TensorDict({("agents", "observation"): torch.randn(4, 3, 18)}, batch_size=[4])
        >>> actor(td)["agents", "action"].shape
        torch.Size([4, 3, 5])
        >>> bool(actor(td)["agents", "action"].abs().max() <= 1)
        True
    """
    mlp = AgentMLP(
        n_agent_inputs,
        n_agent_actions,
        n_agents,
        share_params=share_params,
        num_cells=num_cells,
        activation_class=activation_class,
        layer_norm=layer_norm,
        device=device,
    )
    preactivation = (group, preactivation_key)
    action = (group, action_key)
    low, high = _tanh_bounds(action_spec, device)
    selected_out_keys: list[NestedKey] = (
        [action, preactivation] if write_preactivation else [action]
    )
    return TensorDictSequential(
        TensorDictModule(mlp, in_keys=[(group, observation_key)], out_keys=[preactivation]),
        TanhModule(in_keys=[preactivation], out_keys=[action], low=low, high=high),
        selected_out_keys=selected_out_keys,
    )


def _tanh_bounds(
    action_spec: TensorSpec | None, device: torch.device | str | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The bounds the tanh output is rescaled to: the spec's, else ``[-1, 1]``, on ``device``."""
    if action_spec is not None:
        low, high = action_bounds_from_spec(action_spec)
    else:
        low, high = -torch.ones(()), torch.ones(())
    if device is not None:
        low, high = low.to(device), high.to(device)
    return low, high
