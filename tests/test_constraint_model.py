"""Specifications of the constraint models g(o; w_k) ≈ ∂c/∂a (the constraint jacobian)."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.envs.actuators import ThrustActuator
from torchrl_safe_marl.envs.scripted import TargetSeekingUAVController
from torchrl_safe_marl.safety import (
    AnalyticConstraintModel,
    ConstraintModelConfig,
    LearnedConstraintModel,
    SafetyLayer,
    SafetyTransform,
)
from torchrl_safe_marl.safety.pretrain import (
    collect_transitions,
    evaluate_constraint_model,
    fit_constraint_model,
)
from torchrl_safe_marl.training import builders

CONF = Path(__file__).resolve().parents[1] / "conf"


pytestmark = pytest.mark.usefixtures("single_thread")


def test_learned_model_writes_one_jacobian_row_per_agent_and_constraint():
    model = LearnedConstraintModel(7, 2, 4)
    td = TensorDict({("agents", "observation"): torch.randn(5, 3, 7)}, [5])
    out = model(td)
    assert out["agents", "constraint_jacobian"].shape == (5, 3, 4, 2)
    assert model.in_keys == [("agents", "observation")]
    assert model.out_keys == [("agents", "constraint_jacobian")]


def test_learned_model_has_one_hidden_layer_of_ten_units_per_constraint_by_default():
    model = LearnedConstraintModel(7, 2, 4)
    assert model.config.hidden == 10
    assert model.weight_in.shape == (4, 7, 10)
    assert model.weight_out.shape == (4, 10, 2)


def test_learned_model_constraints_have_separate_networks():
    model = LearnedConstraintModel(3, 2, 3)
    jacobian = model.jacobian(torch.randn(8, 3))
    jacobian[:, 1].sum().backward()
    assert model.weight_out.grad[1].abs().sum() > 0
    assert model.weight_out.grad[0].abs().sum() == 0
    assert model.weight_in.grad[2].abs().sum() == 0


def test_loss_is_dalals_squared_linearization_error():
    model = LearnedConstraintModel(3, 2, 2)
    obs, action = torch.randn(6, 3), torch.randn(6, 2)
    constraint, next_constraint = torch.randn(6, 2), torch.randn(6, 2)
    jacobian = model.jacobian(obs)
    expected = (next_constraint - (constraint + (jacobian * action[:, None]).sum(-1))).square()
    torch.testing.assert_close(
        model.loss(obs, action, constraint, next_constraint, reduction="none"), expected
    )
    torch.testing.assert_close(
        model.loss(obs, action, constraint, next_constraint), expected.mean()
    )
    with pytest.raises(ValueError, match="reduction"):
        model.loss(obs, action, constraint, next_constraint, reduction="max")


def test_learned_model_fits_a_linear_jacobian():
    torch.manual_seed(0)
    true_map = torch.randn(2, 4, 2) * 0.5  # g_k(o) = W_k o

    def sample(n):
        obs, action = torch.randn(n, 4), torch.rand(n, 2) * 2 - 1
        constraint = torch.randn(n, 2)
        jacobian = torch.einsum("kod,no->nkd", true_map, obs)
        return obs, action, constraint, constraint + (jacobian * action[:, None]).sum(-1)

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
    assert regrouped.out_keys == [("agents", "constraint_jacobian")]


def test_learned_model_rejects_a_bad_configuration_or_observation():
    with pytest.raises(ValueError, match="activation"):
        LearnedConstraintModel(3, 2, 1, activation="sigmoid")
    with pytest.raises(ValueError, match="num_constraints"):
        LearnedConstraintModel(3, 2, 0)
    with pytest.raises(ValueError, match=r"expected \[\*, O\] with O = 3"):
        LearnedConstraintModel(3, 2, 1).jacobian(torch.zeros(4, 5))


def test_analytic_model_leaves_the_env_jacobian_where_the_layer_reads_it():
    jac = torch.randn(2, 3, 4, 2)
    td = TensorDict({("agents", "constraint_jacobian"): jac}, [2])
    out = AnalyticConstraintModel()(td)
    assert out["agents", "constraint_jacobian"] is jac
    assert AnalyticConstraintModel(out_key=("agents", "g"))(td)["agents", "g"] is jac


def test_analytic_model_explains_a_missing_jacobian():
    with pytest.raises(KeyError, match="LearnedConstraintModel"):
        AnalyticConstraintModel()(TensorDict({}, [2]))


def test_both_models_write_the_same_key_for_a_group():
    learned = LearnedConstraintModel(3, 2, 1, group="agent")
    analytic = AnalyticConstraintModel(group="agent")
    assert learned.out_keys == analytic.out_keys == [("agent", "constraint_jacobian")]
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
    # (NaN where fewer than ten held-out transitions can bind)
    assert not math.isnan(report.jacobian_r2_near[0])
    assert all(math.isnan(near) or near <= 1.0 for near in report.jacobian_r2_near)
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
    jacobian, what the analytic model gives the per-agent layer."""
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


# ------------------------------------------------------------- action-input model g(o, a)


def _uav_like_td(num_envs: int = 4, n_agents: int = 3, n_constraints: int = 2, seed: int = 0):
    """Observations, actions, constraints and pair partners (``-1`` in the last slot)."""
    gen = torch.Generator().manual_seed(seed)
    own = torch.arange(n_agents).view(1, -1, 1)
    partner = (own + 1 + torch.arange(n_constraints)) % n_agents  # [1, N, K]
    partner[..., -1] = -1  # e.g. the floor: no partner
    return TensorDict(
        {
            ("agents", "observation"): torch.randn(num_envs, n_agents, 7, generator=gen),
            ("agents", "action"): torch.rand(num_envs, n_agents, 2, generator=gen) * 2 - 1,
            ("agents", "constraint"): -torch.rand(num_envs, n_agents, n_constraints, generator=gen),
            ("agents", "constraint_partner"): partner.expand(num_envs, -1, -1).clone(),
        },
        [num_envs],
    )


def test_action_input_model_reads_the_action_and_writes_a_linearization():
    model = LearnedConstraintModel(7, 2, 2, action_input=True, coupled=True)
    assert model.weight_in.shape == (2, 7 + 2, 10)  # [K, O + A, H]
    assert ("agents", "action") in model.in_keys
    assert ("agents", "constraint_partner") in model.in_keys
    out = model(_uav_like_td())
    assert out["agents", "constraint_jacobian"].shape == (4, 3, 2, 2)
    assert out["agents", "constraint_prediction"].shape == (4, 3, 2)
    assert out["agents", "constraint_partner_jacobian"].shape == (4, 3, 2, 2)
    # the constraint without a partner has no partner jacobian
    assert (out["agents", "constraint_partner_jacobian"][..., -1, :] == 0).all()
    own_only = LearnedConstraintModel(7, 2, 2, action_input=True)
    assert ("agents", "constraint_partner") not in own_only.in_keys
    assert ("agents", "constraint_partner_jacobian") not in own_only(_uav_like_td()).keys(True)


def _predicted_change(model, observation, action):
    return model.linearize(observation, action)[0]


def test_action_input_model_gradient_is_the_exact_action_derivative_of_its_prediction():
    torch.manual_seed(0)
    for activation in ("relu", "tanh", "elu"):
        model = LearnedConstraintModel(5, 2, 3, hidden=8, activation=activation, action_input=True)
        model = model.double()
        obs = torch.randn(6, 5, dtype=torch.double)
        action = torch.rand(6, 2, dtype=torch.double) * 2 - 1
        _, jacobian = model.linearize(obs, action)
        expected = torch.stack(
            [
                torch.autograd.functional.jacobian(
                    functools.partial(_predicted_change, model, obs[i]), action[i]
                )
                for i in range(6)
            ]
        )  # [6, K, A]
        torch.testing.assert_close(jacobian, expected)


def test_action_input_model_predicts_with_the_partner_held_at_its_action():
    """ĉ = c + f(o, ā_i) − f(o, ā_j): the pair model of the fit, at the linearization point."""
    model = LearnedConstraintModel(7, 2, 2, action_input=True, coupled=True)
    td = _uav_like_td()
    out = model(td.clone())
    obs, action = td["agents", "observation"], td["agents", "action"]
    partner = td["agents", "constraint_partner"]
    partner_action = torch.stack([action[b, partner[b].clamp_min(0)] for b in range(4)]) * (
        partner >= 0
    ).unsqueeze(-1)  # [B, N, K, A]
    expected = model.predict(obs, td["agents", "constraint"], action, partner_action)
    torch.testing.assert_close(out["agents", "constraint_prediction"], expected)


def test_observation_only_prediction_is_unchanged_by_the_pair_form():
    """Without action input f(o, a) − f(o, a_j) is Dalal's gᵀ(a − a_j)."""
    model = LearnedConstraintModel(3, 2, 2)
    obs, action = torch.randn(6, 3), torch.rand(6, 2)
    partner_action, constraint = torch.rand(6, 2, 2), torch.randn(6, 2)
    jacobian = model.jacobian(obs)
    expected = constraint + (jacobian * (action.unsqueeze(-2) - partner_action)).sum(-1)
    torch.testing.assert_close(model.predict(obs, constraint, action, partner_action), expected)


def test_action_input_model_needs_the_action():
    with pytest.raises(ValueError, match="needs the action"):
        LearnedConstraintModel(3, 2, 1, action_input=True).jacobian(torch.zeros(4, 3))


def test_layer_reevaluates_the_action_input_model_at_each_iterate():
    model = LearnedConstraintModel(7, 2, 2, action_input=True, coupled=True)
    seen = []
    model.register_forward_pre_hook(
        lambda module, args: seen.append(args[0]["agents", "action"].clone())
    )
    layer = SafetyLayer(model, solver="qp", margin=0.05, iterations=3)
    assert layer.linearizes_at_action
    td = _uav_like_td()
    td["agents", "constraint"] = td["agents", "constraint"].abs()  # all active
    proposal = td["agents", "action"].clone()
    first = SafetyLayer(model, solver="qp", margin=0.05, iterations=1)(td.clone())
    seen.clear()
    layer(td)
    assert len(seen) == 3
    torch.testing.assert_close(seen[0], proposal)  # linearized at ã first,
    torch.testing.assert_close(seen[1], first["agents", "action"])  # then at the first a*
    assert not torch.equal(seen[2], seen[1])


def test_layer_evaluates_the_observation_only_model_once():
    model = LearnedConstraintModel(7, 2, 2)
    calls = []
    model.register_forward_pre_hook(lambda module, args: calls.append(1))
    layer = SafetyLayer(model, iterations=3)
    assert not layer.linearizes_at_action
    layer(_uav_like_td())
    assert len(calls) == 1


def test_action_input_model_saves_and_loads_its_configuration(tmp_path):
    options = {"action_input": True, "coupled": True, "partner_observation": True}
    model = LearnedConstraintModel(7, 2, 2, hidden=6, group="uavs", **options)
    model.set_normalization(torch.arange(7.0), torch.full((7,), 2.0))
    path = tmp_path / "g.pt"
    model.save(path)
    loaded = LearnedConstraintModel.load(path)
    assert loaded.config == ConstraintModelConfig(7, 2, 2, hidden=6, **options)
    assert loaded.in_keys == model.in_keys
    assert loaded.out_keys == model.out_keys
    td = _uav_like_td().rename_key_(("agents",), ("uavs",))
    torch.testing.assert_close(
        loaded(td.clone())["uavs", "constraint_prediction"],
        model(td.clone())["uavs", "constraint_prediction"],
    )


def test_a_model_saved_before_action_input_existed_still_loads(tmp_path):
    model = LearnedConstraintModel(5, 2, 3, hidden=4, group="agent")
    path = tmp_path / "old.pt"
    old_config = {  # what save() wrote then: no action_input, no coupled, two keys
        "observation_dim": 5,
        "action_dim": 2,
        "num_constraints": 3,
        "hidden": 4,
        "activation": "relu",
    }
    torch.save(
        {
            "config": old_config,
            "keys": {
                "observation_key": ("agent", "observation"),
                "out_key": ("agent", "constraint_jacobian"),
            },
            "state_dict": model.state_dict(),
        },
        path,
    )
    loaded = LearnedConstraintModel.load(path)
    assert not loaded.config.action_input
    assert loaded.in_keys == [("agent", "observation")]
    assert loaded.out_keys == [("agent", "constraint_jacobian")]  # the key's former name
    obs = torch.randn(4, 5)
    torch.testing.assert_close(loaded.jacobian(obs), model.jacobian(obs))


# --------------------------------------------------------------- behaviour data and UAV fits


def uav_state(observation: torch.Tensor) -> TensorDict:
    """The state keys a UAV controller reads, from the UAV's full observation
    ``[p (3), v (3), p_target (3), …]`` of single transitions ``[T, O]``."""
    return TensorDict(
        {
            ("agents", "position"): observation[:, None, 0:3],
            ("agents", "velocity"): observation[:, None, 3:6],
            ("agents", "goal"): observation[:, None, 6:9],
        },
        [observation.shape[0]],
    )


def test_collect_transitions_takes_a_behaviour_policys_actions():
    env = ParticleEnv("uav", num_envs=4, n_agents=3, seed=0)
    data = collect_transitions(
        env, 4, steps_per_episode=5, seed=0, policy=TargetSeekingUAVController()
    )
    expected = TargetSeekingUAVController()(uav_state(data["observation"]))["agents", "action"]
    expected = expected.squeeze(1)
    torch.testing.assert_close(data["action"], expected)
    assert data["force_jacobian"].shape == (data.shape[0], 3, 3)


def test_collect_transitions_mixes_random_actions_into_the_behaviour():
    env = ParticleEnv("uav", num_envs=8, n_agents=3, seed=0)
    policy = TargetSeekingUAVController()
    data = collect_transitions(
        env, 8, steps_per_episode=10, seed=0, policy=policy, random_fraction=0.5
    )
    scripted = policy(uav_state(data["observation"]))["agents", "action"].squeeze(1)
    kept = (data["action"] - scripted).abs().amax(-1) < 1e-6
    assert 0.35 < kept.float().mean() < 0.65
    assert (data["action"].abs() <= 1).all()
    with pytest.raises(ValueError, match="give a policy"):
        collect_transitions(env, 8, random_fraction=0.5)


def test_target_seeking_behaviour_brings_more_transitions_near_a_collision_than_random_actions():
    env = ParticleEnv("uav", num_envs=32, n_agents=5, seed=0)
    random_data = collect_transitions(env, 32, seed=0)
    seeking = collect_transitions(
        env, 32, seed=0, policy=TargetSeekingUAVController(), random_fraction=0.2, action_noise=0.2
    )

    def share_near(data):  # the nearest UAV's constraint within 0.1 of binding
        return (data["constraint"][:, 0] > -0.1).float().mean()

    assert share_near(seeking) > 2 * share_near(random_data)


@pytest.fixture(scope="module")
def uav_data():
    env = ParticleEnv("uav", num_envs=50, n_agents=3, seed=0)
    return collect_transitions(
        env,
        300,
        seed=0,
        policy=TargetSeekingUAVController(),
        random_fraction=0.3,
        action_noise=0.3,
        partner_observation=True,
    )


def test_action_input_model_predicts_the_uav_constraints_better_than_dalals(uav_data):
    """The thrust is not linear in (pitch, yaw): g(o) cannot follow it, g(o, a) can."""
    options = {"hidden": 32, "epochs": 8, "batch_size": 256, "lr": 3e-3, "data": uav_data}
    _, observation_only = fit_constraint_model(None, **options)
    _, action_input = fit_constraint_model(None, action_input=True, **options)
    assert action_input.action_input and not observation_only.action_input
    for k in range(2):  # the pair constraints
        assert action_input.heldout_r2_change[k] > observation_only.heldout_r2_change[k] + 0.1


def test_partner_observation_improves_the_nearest_uavs_prediction(uav_data):
    """A pair constraint is about the pair's relative state: with the partner's own
    observation it is a linear function of the input, not a pick among the others."""
    options = {"hidden": 32, "epochs": 8, "batch_size": 256, "lr": 3e-3, "data": uav_data}
    _, own = fit_constraint_model(None, action_input=True, **options)
    _, pair = fit_constraint_model(None, action_input=True, partner_observation=True, **options)
    assert pair.partner_observation
    assert pair.heldout_r2_change[0] > own.heldout_r2_change[0] + 0.08


def test_fit_report_compares_with_the_envs_force_jacobian_model(uav_data):
    _, without = fit_constraint_model(None, data=uav_data, epochs=1)
    assert without.analytic_r2_change is None
    model, report = fit_constraint_model(
        None, data=uav_data, epochs=1, action_input=True, actuator=ThrustActuator(accel=2.0)
    )
    assert len(report.analytic_r2_change) == len(report.jacobian_r2) == 3
    assert min(report.analytic_r2_change) > 0.5  # the exact first order, curvature aside
    assert all(near <= report.num_heldout for near in report.num_heldout_near)
    assert report.num_heldout_near[0] > 0
    assert "r2_change_near" in report.summary()


def test_partner_observation_model_reads_each_constraints_partners_observation():
    model = LearnedConstraintModel(7, 2, 2, partner_observation=True)
    assert model.weight_in.shape == (2, 7 + 7, 10)  # [K, O + O, H]
    assert ("agents", "constraint_partner") in model.in_keys
    td = _uav_like_td()
    jacobian = model(td.clone())["agents", "constraint_jacobian"]
    obs, partner = td["agents", "observation"], td["agents", "constraint_partner"]
    # changing an agent's observation changes the constraints that have it as partner
    changed = td.clone()
    changed["agents", "observation"][:, 1] += 1.0
    jacobian_changed = model(changed)["agents", "constraint_jacobian"]
    partnered = (partner == 1).unsqueeze(-1).expand_as(jacobian)
    own = torch.zeros_like(partnered)
    own[:, 1] = True
    unaffected = ~(partnered | own)
    assert not torch.allclose(jacobian_changed[partnered], jacobian[partnered])
    torch.testing.assert_close(jacobian_changed[unaffected], jacobian[unaffected])
    assert obs.shape[-1] == 7
    with pytest.raises(ValueError, match="partner"):
        model.jacobian(obs)


def test_evaluate_constraint_model_scores_a_fit_on_other_transitions(uav_data):
    model, _ = fit_constraint_model(None, data=uav_data, epochs=2, partner_observation=True)
    env = ParticleEnv("uav", num_envs=8, n_agents=3, seed=1)
    other = collect_transitions(env, 8, seed=1, partner_observation=True)
    report = evaluate_constraint_model(model, other, actuator=ThrustActuator(accel=2.0))
    assert report.num_heldout == other.shape[0] and report.num_train == 0
    assert report.partner_observation and report.coupled
    assert len(report.heldout_r2_change_near) == len(report.analytic_r2_change) == 3
    with pytest.raises(ValueError, match="partner observations"):
        evaluate_constraint_model(model, other.exclude("partner_observation"))
