"""The speed-limit constraint (a constraint type of its own, joined to the collision
constraints with ``Constraints.cat``): exact for the next step, and kept by the layer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.envs.scenarios import make_scenario
from torchrl_safe_marl.envs.scenarios.speed_limit import speed_limit_constraints
from torchrl_safe_marl.envs.scripted import GoToGoalController
from torchrl_safe_marl.safety import AnalyticConstraintModel, SafetyLayer

pytestmark = pytest.mark.usefixtures("single_thread")


def test_the_value_plus_the_jacobian_times_the_action_is_the_next_velocity_bound() -> None:
    scenario = make_scenario("swarm", n_agents=8, density=0.05, speed_limit=0.3)  # far apart
    world = scenario.make_world(num_envs=4)
    rng = np.random.default_rng(0)
    scenario.reset_world(world, np.arange(4), rng)
    world.vel[:, :8] = rng.uniform(-0.3, 0.3, (4, 8, 2))
    world.state_changed()
    terms = speed_limit_constraints(world, 0.3, scenario.force_gain(world))
    action = rng.uniform(-1, 1, (4, 8, 2))
    predicted = terms.value + np.einsum("bnka,bna->bnk", terms.jacobian, action)
    world.step(scenario.accel * action)
    signed = np.repeat(world.agent_vel, 2, axis=-1) * np.tile([1.0, -1.0], 2)
    np.testing.assert_allclose(predicted, signed - 0.3, atol=1e-12)


def test_the_swarm_joins_the_speed_limit_after_its_collision_constraints() -> None:
    plain = ParticleEnv("swarm", num_envs=2, n_agents=8, seed=0)
    limited = ParticleEnv("swarm", num_envs=2, n_agents=8, seed=0, speed_limit=0.3)
    check_env_specs(limited)
    plain.set_seed(1)
    limited.set_seed(1)
    before, after = plain.reset(), limited.reset()
    k = before["agents", "constraint"].shape[-1]
    assert after["agents", "constraint"].shape[-1] == k + 4
    torch.testing.assert_close(
        after["agents", "constraint"][..., :k], before["agents", "constraint"]
    )
    assert (after["agents", "constraint_partner"][..., k:] == -1).all()


def test_behind_the_layer_the_go_to_goal_controller_keeps_the_speed_limit() -> None:
    env = ParticleEnv("swarm", num_envs=4, n_agents=8, seed=0, speed_limit=0.3)
    layer = SafetyLayer(AnalyticConstraintModel(), solver="qp", soft=True, rho=100.0)
    speeds = {}
    for name, policy in {
        "alone": GoToGoalController(),
        "layer": TensorDictSequential(GoToGoalController(), layer),
    }.items():
        env.set_seed(0)
        with torch.no_grad():
            rollout = env.rollout(60, policy, break_when_any_done=False)
        speeds[name] = rollout["next", "agents", "velocity"].abs().max().item()
    assert speeds["alone"] > 0.45  # the controller alone flies at the world's 0.5
    assert speeds["layer"] <= 0.3 + 1e-3
