"""Specifications of the constraint sensitivity models g(o; w_k)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.safety import (
    AnalyticConstraintModel,
    ConstraintModelConfig,
    LearnedConstraintModel,
    SafetyLayer,
    SafetyTransform,
)
from torchrl_safe_marl.safety.pretrain import collect_transitions, fit_constraint_model
from torchrl_safe_marl.training import builders

CONF = Path(__file__).resolve().parents[1] / "conf"


pytestmark = pytest.mark.usefixtures("single_thread")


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


# --------------------------------------------------------------------------- pretrain


@pytest.fixture(scope="module")
def navigation_data():
    env = ParticleEnv("navigation", num_envs=16, n_agents=3, seed=0)
    return collect_transitions(env, num_episodes=96, seed=0)


def test_collect_transitions_flattens_every_agent_step(navigation_data):
    data = navigation_data
    assert data.shape == (6 * 16 * 25 * 3,)  # rollouts · worlds · steps · agents
    assert data["observation"].shape[-1] == 18
    assert data["action"].shape == (data.shape[0], 2)
    assert data["constraint"].shape == data["next_constraint"].shape == (data.shape[0], 2)
    assert data["jacobian"].shape == (data.shape[0], 2, 2)
    assert data["valid"].dtype == torch.bool
    assert data["valid"].float().mean() > 0.8
    assert (data["action"].abs() <= 1).all()


def test_collect_transitions_pairs_each_constraint_with_its_partners_action():
    env = ParticleEnv("navigation", num_envs=2, n_agents=3, seed=1)
    data = collect_transitions(env, num_episodes=2, steps_per_episode=3, seed=1)
    action = data["action"].view(2, 3, 3, 2)  # [worlds, steps, agents, A]
    partner_action = data["partner_action"].view(2, 3, 3, 2, 2)  # [.., agents, K, A]
    for agent in range(3):
        others = [j for j in range(3) if j != agent]
        for k in range(2):
            seen = partner_action[0, 0, agent, k]
            assert any(torch.equal(seen, action[0, 0, j]) for j in others)


def test_collect_transitions_is_reproducible_and_leaves_the_global_rng_alone():
    env = ParticleEnv("navigation", num_envs=4, n_agents=2, seed=0)
    torch.manual_seed(123)
    state = torch.get_rng_state()
    first = collect_transitions(env, num_episodes=4, seed=5)
    assert torch.equal(torch.get_rng_state(), state)
    second = collect_transitions(env, num_episodes=4, seed=5)
    assert torch.equal(first["action"], second["action"])


def test_fit_constraint_model_predicts_the_navigation_constraints(navigation_data):
    model, report = fit_constraint_model(None, data=navigation_data, epochs=20, lr=3e-3)
    assert isinstance(model, LearnedConstraintModel)
    assert report.coupled
    assert len(report.heldout_r2) == len(report.heldout_mse) == 2
    assert min(report.heldout_r2) > 0.9  # of c′
    assert all(m < b for m, b in zip(report.heldout_mse, report.baseline_mse, strict=True))
    # the first-order fit explains part of the change, no more than the exact jacobian
    for learned, exact in zip(report.heldout_r2_change, report.analytic_r2_change, strict=True):
        assert 0.2 < learned <= exact + 0.02
    assert report.train_loss[-1] < report.train_loss[0]
    assert "r2_next" in report.summary()
    # g itself against the env's jacobian, overall and where the constraint can bind
    assert len(report.jacobian_r2) == len(report.jacobian_r2_near) == 2
    assert min(report.jacobian_r2) > 0.3
    assert all(near <= 1.0 for near in report.jacobian_r2_near)
    assert "jacobian_r2_near" in report.summary()


def test_fit_constraint_model_collects_its_own_data_from_an_env():
    env = ParticleEnv("navigation", num_envs=8, n_agents=3, seed=0)
    model, report = fit_constraint_model(env, num_episodes=16, epochs=2, seed=3)
    assert report.num_train + report.num_heldout == 2 * 8 * 25 * 3
    assert model.config.hidden == 10
    assert model.in_keys == [("agents", "observation")]


def test_fit_constraint_model_fits_own_action_model_without_partners(navigation_data):
    data = navigation_data.exclude("partner_action", "valid")
    _, report = fit_constraint_model(None, data=data, epochs=5, lr=3e-3)
    assert not report.coupled
    assert min(report.heldout_r2) > 0.8
    with pytest.raises(ValueError, match="partner"):
        fit_constraint_model(None, data=data, coupled=True)


def test_fitted_model_in_a_safety_transform_reduces_collisions(navigation_data):
    def collisions(env):
        torch.manual_seed(0)
        env.set_seed(0)
        rollout = env.rollout(100, break_when_any_done=False)
        return rollout["next", "agents", "info", "collisions"].sum().item()

    model, _ = fit_constraint_model(None, data=navigation_data, epochs=20, lr=3e-3)
    plain = collisions(ParticleEnv("navigation", num_envs=8, n_agents=3))
    layer = SafetyLayer(model, solver="joint", margin=0.05)
    safe = collisions(
        TransformedEnv(ParticleEnv("navigation", num_envs=8, n_agents=3), SafetyTransform(layer))
    )
    assert plain > 0
    assert safe < 0.6 * plain


@pytest.mark.parametrize("scenario", ["navigation", "obstacles"])
def test_app_fits_the_pair_model_with_the_partners_action(scenario):
    """``safety=learned`` fits c′ ≈ c + gᵀ(a − a_partner): g is then the own-action
    sensitivity, what the analytic model gives the per-agent layer."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                "safety=learned",
                f"env={scenario}",
                "env.num_envs=8",
                "safety.pretrain.episodes=16",
                "safety.pretrain.epochs=2",
            ],
        )
    env = builders.build_env(cfg, seed=0)
    model, report = builders.build_constraint_model(cfg, env, fit=True)
    assert report.coupled
    assert model.config.hidden == cfg.safety.pretrain.hidden
    assert len(report.jacobian_r2) == env.observation_spec["agents", "constraint"].shape[-1]
