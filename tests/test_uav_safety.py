"""The safety layer on the 3-D UAV task: the thrust's analytic model and re-linearization."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from app_config import compose_config
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.envs.actuators import ThrustActuator
from torchrl_safe_marl.envs.scripted import TargetSeekingUAVController
from torchrl_safe_marl.envs.simulator import ParticleSimulator
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.safety import AnalyticConstraintModel, SafetyLayer
from torchrl_safe_marl.training import builders


def test_thrust_jacobian_matches_autograd() -> None:
    actuator = ThrustActuator(accel=2.0)
    action = torch.empty(16, 2).uniform_(-1, 1)
    expected = torch.func.vmap(torch.func.jacrev(actuator.force))(action)  # [16, 3, 2]
    torch.testing.assert_close(actuator.jacobian(action), expected)


def _moving_pair() -> ParticleSimulator:
    """Two UAVs flying towards each other's side, apart and below the speed limit."""
    sim = ParticleSimulator("uav", num_envs=1, n_agents=2, seed=0)
    sim.reset()
    sim.world.pos[0, :2] = [[-0.4, 0.0, 0.5], [0.4, 0.05, 0.55]]
    sim.world.vel[0, :2] = [[0.3, 0.02, 0.0], [-0.25, 0.0, 0.03]]
    sim.world.state_changed()
    return sim


def _constraints_after(sim: ParticleSimulator, force: np.ndarray) -> np.ndarray:
    """The constraint values after one step of the world under the thrust ``force``."""
    world = copy.deepcopy(sim.world)
    world.step(force[None])
    return sim.scenario.constraints(world).value[0]  # [N, K]


def test_uav_force_jacobian_matches_finite_differences() -> None:
    sim = _moving_pair()
    jacobian = sim.observe().constraints.force_jacobian[0]  # [N, K, 3]
    eps = 1e-6
    for agent in range(2):
        for dim in range(3):
            step = np.zeros((2, 3))
            step[agent, dim] = eps
            central = (_constraints_after(sim, step) - _constraints_after(sim, -step)) / (2 * eps)
            np.testing.assert_allclose(jacobian[agent, :, dim], central[agent], atol=1e-6)
            # the pair row of the other UAV moves with the negated jacobian
            np.testing.assert_allclose(
                -jacobian[1 - agent, 0, dim], central[1 - agent, 0], atol=1e-6
            )


def _linearized(sim: ParticleSimulator, action: np.ndarray) -> TensorDict:
    constraints = sim.observe().constraints
    td = TensorDict(
        {
            ("agents", "constraint"): torch.tensor(constraints.value),
            ("agents", "constraint_partner"): torch.tensor(constraints.partner),
            ("agents", "constraint_force_jacobian"): torch.tensor(constraints.force_jacobian),
            ("agents", "action"): torch.tensor(action[None]),
        },
        [1],
    )
    return AnalyticConstraintModel(actuator=sim.scenario.actuator())(td)


def test_uav_model_linearizes_at_the_proposed_action() -> None:
    sim = _moving_pair()
    action = np.array([[0.1, 0.05], [-0.2, 0.9]])  # ā, pitch and yaw of both UAVs
    out = _linearized(sim, action)
    jacobian = out["agents", "constraint_jacobian"][0].numpy()  # [N, K, A]
    partner_jacobian = out["agents", "constraint_partner_jacobian"][0].numpy()
    prediction = out["agents", "constraint_prediction"][0].numpy()  # [N, K]
    eps = 1e-6
    for agent in range(2):
        for dim in range(2):
            step = np.zeros_like(action)
            step[agent, dim] = eps
            plus = _linearized(sim, action + step)["agents", "constraint_prediction"][0].numpy()
            minus = _linearized(sim, action - step)["agents", "constraint_prediction"][0].numpy()
            central = (plus - minus) / (2 * eps)
            np.testing.assert_allclose(jacobian[agent, :, dim], central[agent], atol=1e-6)
            np.testing.assert_allclose(
                partner_jacobian[1 - agent, 0, dim], central[1 - agent, 0], atol=1e-6
            )
    # the prediction at ā against the step the world takes: the floor rows are linear in
    # the force; the pair rows leave out the curvature of the path's closest point and
    # the shortening of the path that no action makes (which only lowers c)
    force = sim.scenario.action_force(sim.world, action[None])[0]
    actual = _constraints_after(sim, force)
    np.testing.assert_allclose(prediction[:, 1], actual[:, 1], atol=1e-9)
    np.testing.assert_allclose(prediction[:, 0], actual[:, 0], atol=5e-3)


def _rollout_collisions(env: ParticleEnv, policy) -> float:
    rollout = env.rollout(25, policy, break_when_any_done=False)
    return rollout["next", "agents", "info", "collisions"].sum().item()


def test_uav_layer_keeps_a_nearly_head_on_pair_apart() -> None:
    # (exactly head-on, the thrust's sensitivity to pitch and yaw is orthogonal to the
    # pair's line: the linearization sees no way out, docs/safety.md)
    env = ParticleEnv("uav", num_envs=1, n_agents=2, seed=0)

    def head_on(td):
        sim = env.simulator
        pos = [[-0.6, 0, 0.5], [0.6, 0.05, 0.55], [0.6, 0.05, 0.55], [-0.6, 0, 0.5]]
        sim.world.pos[0, :4] = pos
        sim.world.vel[0] = 0.0
        sim.scenario.prev_distance[:] = 1.2
        sim.scenario._last_distance[:] = 1.2
        sim.world.state_changed()
        return env._build(sim.observe(), None, np.zeros(1, bool), np.zeros(1, bool))

    controller = TargetSeekingUAVController()
    model = AnalyticConstraintModel(actuator=env.scenario.actuator())
    layer = SafetyLayer(model, margin=0.05, iterations=3)
    collisions = {}
    for name, policy in (("plain", controller), ("safe", TensorDictSequential(controller, layer))):
        td = head_on(None)
        total = 0.0
        for _ in range(25):
            td = env.step(policy(td))["next"]
            total += td["agents", "info", "collisions"].sum().item()
        collisions[name] = total
    assert collisions["plain"] > 0
    assert collisions["safe"] == 0


def test_uav_layer_removes_most_collisions_of_target_seeking_flights() -> None:
    env = ParticleEnv("uav", num_envs=16, n_agents=5, seed=3)
    controller = TargetSeekingUAVController()
    plain = _rollout_collisions(env, controller)
    layer = SafetyLayer(AnalyticConstraintModel(actuator=env.scenario.actuator()), margin=0.05)
    env.set_seed(3)
    safe = _rollout_collisions(env, TensorDictSequential(controller, layer))
    assert plain > 0
    assert safe <= 0.05 * plain


@pytest.mark.parametrize("solver", ["qp", "joint"])
def test_relinearized_action_satisfies_kkt_of_its_last_linearization(solver: str) -> None:
    env = ParticleEnv("uav", num_envs=32, n_agents=4, seed=1)
    td = env.reset()
    td = TargetSeekingUAVController()(td)
    for _ in range(8):  # fly the UAVs together so that constraints bind
        td = env.step(td)["next"]
        td = TargetSeekingUAVController()(td)
    proposal = td["agents", "action"].clone()
    model = AnalyticConstraintModel(actuator=env.scenario.actuator())
    rho = 100.0
    options = {"solver": solver, "soft": True, "rho": rho, "margin": 0.05, "tol": 1e-7}
    before_last = SafetyLayer(model, iterations=2, **options)(td.clone())
    last = SafetyLayer(model, iterations=3, **options)(td.clone())
    assert (last["next", "agents", "safety", "lambda"] > 0).any()

    # the last iterate solves the projection of ã linearized at the previous iterate
    point = before_last["agents", "action"]
    linearized = model(td.clone().set(("agents", "action"), point))
    jacobian = linearized["agents", "constraint_jacobian"]  # [B, N, K, A]
    a_star, lam = last["agents", "action"], last["next", "agents", "safety", "lambda"]
    excess = (
        linearized["agents", "constraint_prediction"]
        + (jacobian * (a_star - point).unsqueeze(-2)).sum(-1)
        + 0.05
    )
    if solver == "joint":  # the partners' moves enter the pair rows
        partner = td["agents", "constraint_partner"]
        index = partner.clamp_min(0).unsqueeze(-1).expand(*partner.shape, 2)
        moved = (a_star - point).unsqueeze(-3).expand(*partner.shape[:-1], 4, 2)
        partner_move = torch.gather(moved, -2, index)
        excess = excess + (linearized["agents", "constraint_partner_jacobian"] * partner_move).sum(
            -1
        )
        # stationarity: each agent's multipliers and those of the rows it is partner of
        pull = (lam.unsqueeze(-1) * jacobian).sum(-2)
        pushed = (lam.unsqueeze(-1) * linearized["agents", "constraint_partner_jacobian"]).flatten(
            -3, -2
        )
        flat_partner = partner.flatten(-2)
        pull = pull.index_put(
            (
                torch.arange(32)[:, None].expand_as(flat_partner)[flat_partner >= 0],
                flat_partner[flat_partner >= 0],
            ),
            pushed[flat_partner >= 0],
            accumulate=True,
        )
    else:
        pull = (lam.unsqueeze(-1) * jacobian).sum(-2)
    # KKT of the soft projection (slack penalty ρ: multipliers in [0, ρ])
    assert lam.min() >= 0 and lam.max() <= rho + 1e-4  # dual feasibility
    assert excess[lam < rho - 1e-3].max() <= 1e-5  # primal feasibility where no slack
    assert lam[excess < -1e-5].abs().max() <= 1e-5  # complementary slackness
    torch.testing.assert_close(a_star, (proposal - pull).clamp(-1, 1), atol=1e-4, rtol=0)


def test_layer_calls_an_action_reading_model_once_per_iteration() -> None:
    env = ParticleEnv("uav", num_envs=4, n_agents=3, seed=0)
    model = AnalyticConstraintModel(actuator=env.scenario.actuator())
    calls = []
    model.register_forward_hook(lambda *args: calls.append(1))
    td = TargetSeekingUAVController()(env.reset())
    SafetyLayer(model, iterations=3)(td)
    assert len(calls) == 3
    # a model that does not read the action is linearized once
    linear_env = ParticleEnv("navigation", num_envs=4, n_agents=3, seed=0)
    linear_model = AnalyticConstraintModel()
    linear_calls = []
    linear_model.register_forward_hook(lambda *args: linear_calls.append(1))
    td = linear_env.rand_action(linear_env.reset())
    SafetyLayer(linear_model, iterations=3)(td)
    assert len(linear_calls) == 1


def test_app_builds_the_analytic_layer_on_the_uav() -> None:
    cfg = compose_config(["env=uav", "env.num_envs=2", "safety=layer", "safety.iterations=2"])
    env = builders.build_env(cfg, seed=0)
    layer = builders.build_safety(cfg, env)
    assert isinstance(layer.constraint_model.actuator, ThrustActuator)
    assert layer.iterations == 2
    td = layer(TargetSeekingUAVController()(env.reset()))
    assert td["agents", "action"].shape == (2, 3, 2)
    assert math.isfinite(td["next", "agents", "safety", "correction"].sum().item())


def test_app_fits_the_action_reading_learned_model_on_target_seeking_flights() -> None:
    recipe = [
        "safety=learned",
        "safety.pretrain.action_input=true",
        "safety.pretrain.partner_observation=true",
        "safety.pretrain.behaviour=scripted",
        "safety.pretrain.episodes=8",
        "safety.pretrain.epochs=1",
        "safety.pretrain.batch_size=64",
    ]
    cfg = compose_config(["env=uav", "env.num_envs=4", *recipe])
    env = builders.build_env(cfg, seed=0)
    model, report = builders.build_constraint_model(cfg, env, fit=True)
    assert report is not None and report.num_train > 0
    layer = builders.build_safety(cfg, env, model)
    assert layer.linearizes_at_action
    # an untrained model of the same config takes the fitted one's weights (checkpoints)
    untrained, _ = builders.build_constraint_model(cfg, env, fit=False)
    untrained.load_state_dict(model.state_dict())
    td = layer(TargetSeekingUAVController()(env.reset()))
    assert torch.isfinite(td["agents", "action"]).all()


def test_scripted_pretraining_behaviour_outside_the_uav_names_the_scenario() -> None:
    cfg = compose_config(["env=navigation", "safety=learned", "safety.pretrain.behaviour=scripted"])
    env = builders.build_env(cfg, seed=0, num_envs=2)
    with pytest.raises(ConfigError, match="'navigation'"):
        builders.build_constraint_model(cfg, env, fit=True)
