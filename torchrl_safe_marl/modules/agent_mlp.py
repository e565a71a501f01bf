r"""Per-agent MLPs with stacked weights, evaluated in one batched matmul per layer.

:class:`AgentMLP` computes what :class:`~torchrl.modules.MultiAgentMLP` with
``centralized=False`` computes, :math:`y_i = \mathrm{MLP}_{\theta_i}(x_i)` for every
agent ``i`` of an input ``[*, N, F]``, but keeps each layer's weights of all agents
in one tensor ``[N, out, in]`` (``[out, in]`` with shared parameters) and evaluates a
layer with one :func:`torch.baddbmm` (one :func:`~torch.nn.functional.linear`).
Its parameters are ordinary module parameters, so a call involves no ``vmap`` and no
parameter swap: on the small networks of multi-agent particle tasks these made up
most of the time of a MADDPG gradient step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["AgentLinear", "AgentLayerNorm", "AgentMLP"]


def _agent_shape(n_agents: int, share_params: bool) -> tuple[int, ...]:
    return () if share_params else (n_agents,)


class AgentLinear(nn.Module):
    r"""One affine layer per agent: :math:`y_i = W_i x_i + b_i` on ``[*, N, in]``.

    The weights are initialised as :class:`torch.nn.Linear`'s, independently for
    each agent: :math:`W_i, b_i \sim \mathcal{U}(-1/\sqrt{in}, 1/\sqrt{in})`.

    Args:
        in_features (int): input size of one agent.
        out_features (int): output size of one agent.
        n_agents (int): number of agents ``N``.

    Keyword Args:
        share_params (bool): one weight matrix for all agents. Defaults to ``False``.
        device (torch.device, optional): where to build the parameters.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        n_agents: int,
        *,
        share_params: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        self.n_agents, self.share_params = n_agents, share_params
        agents = _agent_shape(n_agents, share_params)
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(
            torch.empty(*agents, out_features, in_features, device=device).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(
            torch.empty(*agents, out_features, device=device).uniform_(-bound, bound)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Maps ``[*, in]`` (shared) or ``[N, M, in]`` (agent-major, per agent) to the output size."""
        if self.share_params:
            return F.linear(x, self.weight, self.bias)
        return torch.baddbmm(self.bias.unsqueeze(-2), x, self.weight.transpose(-1, -2))

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"n_agents={self.n_agents}, share_params={self.share_params}"
        )


class AgentLayerNorm(nn.Module):
    """Layer normalisation over the features, with a per-agent (or shared) affine transform.

    Args:
        normalized_shape (int): feature size.
        n_agents (int): number of agents ``N``.

    Keyword Args:
        share_params (bool): one affine transform for all agents. Defaults to ``False``.
        eps (float): added to the variance. Defaults to ``1e-5``.
        device (torch.device, optional): where to build the parameters.
    """

    def __init__(
        self,
        normalized_shape: int,
        n_agents: int,
        *,
        share_params: bool = False,
        eps: float = 1e-5,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.normalized_shape, self.eps, self.share_params = normalized_shape, eps, share_params
        agents = _agent_shape(n_agents, share_params)
        self.weight = nn.Parameter(torch.ones(*agents, normalized_shape, device=device))
        self.bias = nn.Parameter(torch.zeros(*agents, normalized_shape, device=device))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalises ``[*, H]`` (shared) or ``[N, M, H]`` (agent-major, per agent)."""
        if self.share_params:
            return F.layer_norm(x, (self.normalized_shape,), self.weight, self.bias, self.eps)
        normalized = F.layer_norm(x, (self.normalized_shape,), eps=self.eps)
        return torch.addcmul(self.bias.unsqueeze(-2), normalized, self.weight.unsqueeze(-2))


class AgentMLP(nn.Module):
    r"""``N`` MLPs, one per agent (or one shared), mapping ``[*, N, F]`` to ``[*, N, out]``.

    .. math::
        y_i = W^{(L)}_i \sigma\big(\ldots \sigma(W^{(1)}_i x_i + b^{(1)}_i) \ldots\big) + b^{(L)}_i,

    with an optional layer norm after every hidden affine layer, before its
    activation (as the layer-norm actors of parameter-space noise use; Plappert
    et al. 2017, §3). It is a drop-in for
    ``MultiAgentMLP(centralized=False, share_params=...)`` (same parameter count
    and initialisation scheme) with ordinary, stacked parameters: see the module
    docstring for why.

    Args:
        n_agent_inputs (int): input size ``F`` of one agent.
        n_agent_outputs (int): output size of one agent.
        n_agents (int): number of agents ``N``.

    Keyword Args:
        share_params (bool): one network for all agents. Defaults to ``False``.
        num_cells (int or sequence of int): hidden sizes; an int means two layers
            of that size. Defaults to ``(64, 64)``.
        activation_class (type): hidden activation. Defaults to :class:`~torch.nn.ReLU`.
        layer_norm (bool): layer norm after every hidden affine layer. Defaults to ``False``.
        device (torch.device, optional): where to build the parameters.

    Raises:
        ValueError: if the input's agent dim (``-2``) or feature dim does not match.

    Examples:
        >>> import torch
        >>> mlp = AgentMLP(18, 5, n_agents=3, num_cells=[64, 64])
        >>> mlp(torch.randn(1024, 3, 18)).shape
        torch.Size([1024, 3, 5])
        >>> sum(p.numel() for p in mlp.parameters())
        17103
    """

    def __init__(
        self,
        n_agent_inputs: int,
        n_agent_outputs: int,
        n_agents: int,
        *,
        share_params: bool = False,
        num_cells: int | Sequence[int] = (64, 64),
        activation_class: type[nn.Module] = nn.ReLU,
        layer_norm: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        cells = [num_cells, num_cells] if isinstance(num_cells, int) else list(num_cells)
        self.n_agent_inputs, self.n_agent_outputs = n_agent_inputs, n_agent_outputs
        self.n_agents, self.share_params = n_agents, share_params
        sizes = [n_agent_inputs, *cells, n_agent_outputs]
        layers: list[nn.Module] = []
        for index, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(
                AgentLinear(fan_in, fan_out, n_agents, share_params=share_params, device=device)
            )
            if index < len(cells):
                if layer_norm:
                    layers.append(
                        AgentLayerNorm(fan_out, n_agents, share_params=share_params, device=device)
                    )
                layers.append(activation_class())
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Evaluates every agent's network on its row of ``x`` ``[*, N, F]``."""
        if x.ndim < 2 or x.shape[-2] != self.n_agents or x.shape[-1] != self.n_agent_inputs:
            raise ValueError(
                f"AgentMLP expects an input of shape [*, {self.n_agents}, {self.n_agent_inputs}] "
                f"(agents, features), got {list(x.shape)}."
            )
        if self.share_params:
            return self.layers(x)
        leading = x.shape[:-2]
        agent_major = x.reshape(-1, self.n_agents, self.n_agent_inputs).transpose(0, 1)
        y = self.layers(agent_major)  # [N, M, out]
        return y.transpose(0, 1).reshape(*leading, self.n_agents, self.n_agent_outputs)
