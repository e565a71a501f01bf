"""AgentMLP: stacked per-agent MLPs agree with one MLP per agent evaluated in a loop."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torchrl.modules import MultiAgentMLP

from torchrl_safe_marl.modules import AgentLayerNorm, AgentLinear, AgentMLP

N_AGENTS, N_IN, N_OUT = 4, 7, 3


def _loop_reference(mlp: AgentMLP, x: torch.Tensor) -> torch.Tensor:
    """Agent i's network applied to row i, one agent at a time."""
    outputs = []
    for i in range(N_AGENTS):
        h = x[..., i, :]
        for layer in mlp.layers:
            if isinstance(layer, AgentLinear):
                weight = layer.weight if layer.share_params else layer.weight[i]
                bias = layer.bias if layer.share_params else layer.bias[i]
                h = F.linear(h, weight, bias)
            elif isinstance(layer, AgentLayerNorm):
                weight = layer.weight if layer.share_params else layer.weight[i]
                bias = layer.bias if layer.share_params else layer.bias[i]
                h = F.layer_norm(h, (layer.normalized_shape,), weight, bias, layer.eps)
            else:
                h = layer(h)
        outputs.append(h)
    return torch.stack(outputs, -2)


@pytest.mark.parametrize("share_params", [False, True])
@pytest.mark.parametrize("layer_norm", [False, True])
@pytest.mark.parametrize("leading", [(), (5,), (2, 6)])
def test_agent_mlp_equals_one_network_per_agent(share_params, layer_norm, leading):
    torch.manual_seed(0)
    mlp = AgentMLP(
        N_IN, N_OUT, N_AGENTS, share_params=share_params, num_cells=[8, 8], layer_norm=layer_norm
    )
    with torch.no_grad():  # non-trivial affine parameters for the layer norms
        for module in mlp.modules():
            if isinstance(module, AgentLayerNorm):
                module.weight.normal_()
                module.bias.normal_()
    x = torch.randn(*leading, N_AGENTS, N_IN)
    torch.testing.assert_close(mlp(x), _loop_reference(mlp, x))


def test_agents_have_their_own_parameters_unless_shared():
    torch.manual_seed(0)
    x = torch.randn(10, 1, N_IN).expand(10, N_AGENTS, N_IN)  # every agent sees the same input
    separate = AgentMLP(N_IN, N_OUT, N_AGENTS)(x)
    shared = AgentMLP(N_IN, N_OUT, N_AGENTS, share_params=True)(x)
    assert not torch.allclose(separate[:, 0], separate[:, 1])
    torch.testing.assert_close(shared[:, 0], shared[:, 1])


@pytest.mark.parametrize("share_params", [False, True])
def test_parameter_count_matches_torchrl_multiagent_mlp(share_params):
    ours = AgentMLP(N_IN, N_OUT, N_AGENTS, share_params=share_params, num_cells=[16, 16])
    torchrl = MultiAgentMLP(
        N_IN, N_OUT, N_AGENTS, centralized=False, share_params=share_params, depth=2, num_cells=16
    )
    assert sum(p.numel() for p in ours.parameters()) == sum(p.numel() for p in torchrl.parameters())


def test_gradients_reach_every_agents_weights():
    mlp = AgentMLP(N_IN, N_OUT, N_AGENTS)
    mlp(torch.randn(32, N_AGENTS, N_IN)).sum().backward()
    first = mlp.layers[0].weight.grad  # [N, hidden, in]
    assert first.shape == (N_AGENTS, 64, N_IN)
    assert (first.flatten(1).abs().sum(-1) > 0).all()


@pytest.mark.parametrize("shape", [(5, N_AGENTS + 1, N_IN), (5, N_AGENTS, N_IN + 1), (N_IN,)])
def test_wrong_input_shape_is_a_clear_error(shape):
    mlp = AgentMLP(N_IN, N_OUT, N_AGENTS)
    with pytest.raises(ValueError, match=rf"\[\*, {N_AGENTS}, {N_IN}\]"):
        mlp(torch.randn(*shape))
