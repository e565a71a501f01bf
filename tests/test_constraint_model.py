"""Specifications of the constraint sensitivity models g(o; w_k)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_safe_marl.safety import (
    AnalyticConstraintModel,
    ConstraintModelConfig,
    LearnedConstraintModel,
)


def test_learned_model_writes_one_gradient_per_agent_and_constraint():
    model = LearnedConstraintModel(7, 2, 4)
    td = TensorDict({("agents", "observation"): torch.randn(5, 3, 7)}, [5])
    out = model(td)
    assert out["agents", "constraint_grad"].shape == (5, 3, 4, 2)
    assert model.in_keys == [("agents", "observation")]
    assert model.out_keys == [("agents", "constraint_grad")]


def test_learned_model_has_one_hidden_layer_of_ten_units_per_constraint_by_default():
    model = LearnedConstraintModel(7, 2, 4)
    assert model.config.hidden == 10
    assert model.weight_in.shape == (4, 7, 10)
    assert model.weight_out.shape == (4, 10, 2)


def test_learned_model_constraints_have_separate_networks():
    model = LearnedConstraintModel(3, 2, 3)
    grad = model.jacobian(torch.randn(8, 3))
    grad[:, 1].sum().backward()
    assert model.weight_out.grad[1].abs().sum() > 0
    assert model.weight_out.grad[0].abs().sum() == 0
    assert model.weight_in.grad[2].abs().sum() == 0


def test_loss_is_dalals_squared_linearization_error():
    model = LearnedConstraintModel(3, 2, 2)
    obs, action = torch.randn(6, 3), torch.randn(6, 2)
    constraint, next_constraint = torch.randn(6, 2), torch.randn(6, 2)
    grad = model.jacobian(obs)
    expected = (next_constraint - (constraint + (grad * action[:, None]).sum(-1))).square()
    torch.testing.assert_close(
        model.loss(obs, action, constraint, next_constraint, reduction="none"), expected
    )
    torch.testing.assert_close(
        model.loss(obs, action, constraint, next_constraint), expected.mean()
    )
    with pytest.raises(ValueError, match="reduction"):
        model.loss(obs, action, constraint, next_constraint, reduction="max")


def test_learned_model_fits_a_linear_sensitivity():
    torch.manual_seed(0)
    true_map = torch.randn(2, 4, 2) * 0.5  # g_k(o) = W_k o

    def sample(n):
        obs, action = torch.randn(n, 4), torch.rand(n, 2) * 2 - 1
        constraint = torch.randn(n, 2)
        grad = torch.einsum("kod,no->nkd", true_map, obs)
        return obs, action, constraint, constraint + (grad * action[:, None]).sum(-1)

    model = LearnedConstraintModel(4, 2, 2, hidden=32, activation="tanh")
    optim = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(400):
        loss = model.loss(*sample(256))
        optim.zero_grad()
        loss.backward()
        optim.step()
    obs, action, constraint, next_constraint = sample(1000)
    baseline = (next_constraint - constraint).square().mean()
    assert model.loss(obs, action, constraint, next_constraint) < 0.05 * baseline


def test_learned_model_standardises_observations():
    model = LearnedConstraintModel(2, 2, 1)
    plain = LearnedConstraintModel(2, 2, 1)
    plain.load_state_dict(model.state_dict())
    model.set_normalization(torch.full((2,), 3.0), torch.full((2,), 10.0))
    obs = torch.randn(4, 2)
    torch.testing.assert_close(model.jacobian(obs * 10 + 3), plain.jacobian(obs))
    assert "obs_loc" in model.state_dict()


def test_learned_model_saves_and_loads_weights_config_and_keys(tmp_path):
    model = LearnedConstraintModel(5, 3, 2, hidden=6, activation="tanh", group="agent")
    model.set_normalization(torch.arange(5.0), torch.full((5,), 2.0))
    path = tmp_path / "g.pt"
    model.save(path)
    loaded = LearnedConstraintModel.load(path)
    assert loaded.config == ConstraintModelConfig(5, 3, 2, hidden=6, activation="tanh")
    assert loaded.in_keys == [("agent", "observation")]
    obs = torch.randn(4, 5)
    torch.testing.assert_close(loaded.jacobian(obs), model.jacobian(obs))
    regrouped = LearnedConstraintModel.load(path, group="agents")
    assert regrouped.out_keys == [("agents", "constraint_grad")]


def test_learned_model_rejects_a_bad_configuration_or_observation():
    with pytest.raises(ValueError, match="activation"):
        LearnedConstraintModel(3, 2, 1, activation="sigmoid")
    with pytest.raises(ValueError, match="num_constraints"):
        LearnedConstraintModel(3, 2, 0)
    with pytest.raises(ValueError, match=r"expected \[\*, O\] with O = 3"):
        LearnedConstraintModel(3, 2, 1).jacobian(torch.zeros(4, 5))


def test_analytic_model_passes_on_the_env_jacobian():
    jac = torch.randn(2, 3, 4, 2)
    td = TensorDict({("agents", "constraint_jacobian"): jac}, [2])
    out = AnalyticConstraintModel()(td)
    assert out["agents", "constraint_grad"] is jac


def test_analytic_model_explains_a_missing_jacobian():
    with pytest.raises(KeyError, match="LearnedConstraintModel"):
        AnalyticConstraintModel()(TensorDict({}, [2]))


def test_both_models_write_the_same_key_for_a_group():
    learned = LearnedConstraintModel(3, 2, 1, group="agent")
    analytic = AnalyticConstraintModel(group="agent")
    assert learned.out_keys == analytic.out_keys == [("agent", "constraint_grad")]
    assert analytic.in_keys == [("agent", "constraint_jacobian")]
