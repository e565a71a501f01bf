"""The per-agent, per-step safety cost: scenarios, simulator, TorchRL and PettingZoo."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv, parallel_env
from torchrl_safe_marl.envs.scenarios import make_scenario
from torchrl_safe_marl.envs.simulator import ParticleSimulator
from torchrl_safe_marl.safety import AnalyticConstraintModel, SafetyLayer, SafetyTransform

pytestmark = pytest.mark.usefixtures("single_thread")

# Crowded worlds without boundaries or a ground, in which random actions collide.
NO_VIOLATIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "navigation": ("navigation", {"n_agents": 6}),
    "obstacles": ("obstacles", {"n_agents": 4, "n_obstacles": 4}),
    "formation": ("formation", {"n_agents": 5, "n_obstacles": 3}),
    "uav": ("uav", {"n_agents": 6, "uav_size": 0.25, "ground": False}),
    "tag": ("tag", {"n_pursuers": 5, "n_evaders": 3, "n_obstacles": 4}),
}
# Worlds with boundary or ground violations, and the metric that counts them.
WITH_VIOLATIONS: dict[str, tuple[str, dict[str, Any], str]] = {
    "formation_boundary": (
        "formation",
        {"n_agents": 4, "n_obstacles": 2, "boundary": 0.6},
        "out_of_bounds",
    ),
    "unicycle": ("unicycle", {"n_agents": 6, "n_obstacles": 3}, "out_of_bounds"),
    "uav_ground": ("uav", {"n_agents": 4}, "ground_contact"),
}
# The scenarios whose reward penalises collisions, with their default penalty.
PENALISED: dict[str, tuple[str, dict[str, Any], float]] = {
    "navigation": ("navigation", {"n_agents": 6}, 1.0),
    "obstacles": ("obstacles", {"n_agents": 4, "n_obstacles": 4}, 1.0),
    "formation": ("formation", {"n_agents": 4, "n_obstacles": 2, "boundary": 0.6}, 1.0),
    "uav": ("uav", {"n_agents": 6, "uav_size": 0.25}, 10.0),
    "unicycle": ("unicycle", {"n_agents": 6, "n_obstacles": 3}, 5.0),
}


def random_rollout(env: ParticleEnv, steps: int = 25) -> TensorDictBase:
    torch.manual_seed(0)
    return env.rollout(steps, break_when_any_done=False)


def simulate(
    scenario: str, steps: int = 25, **kwargs
) -> tuple[list[np.ndarray], list[np.ndarray], list[dict[str, np.ndarray]]]:
    """Rewards, costs and metrics of ``steps`` random steps of 8 worlds (seed 0)."""
    sim = ParticleSimulator(scenario, num_envs=8, max_steps=steps, seed=0, **kwargs)
    sim.reset()
    rng = np.random.default_rng(1)
    rewards, costs, infos = [], [], []
    for _ in range(steps):
        reward, _, _ = sim.step(rng.uniform(-1, 1, (sim.num_envs, sim.n_agents, sim.action_dim)))
        observed = sim.observe(constraints=False)
        rewards.append(reward)
        costs.append(observed.cost)
        infos.append(observed.info)
    return rewards, costs, infos


@pytest.mark.parametrize("case", list(NO_VIOLATIONS))
def test_cost_is_the_collisions_metric_where_nothing_else_is_violated(case: str) -> None:
    scenario, kwargs = NO_VIOLATIONS[case]
    env = ParticleEnv(scenario, num_envs=8, seed=0, **kwargs)
    rollout = random_rollout(env)["next"]
    total = 0.0
    for group in env.group_map:
        cost = rollout[group, "cost"]
        torch.testing.assert_close(cost, rollout[group, "info", "collisions"])
        total += cost.sum().item()
    assert total > 0  # the worlds are crowded enough to collide


@pytest.mark.parametrize("case", list(WITH_VIOLATIONS))
def test_cost_adds_boundary_and_ground_violations_to_the_collisions(case: str) -> None:
    scenario, kwargs, metric = WITH_VIOLATIONS[case]
    env = ParticleEnv(scenario, num_envs=8, seed=0, **kwargs)
    rollout = random_rollout(env)["next"]
    info = rollout["agents", "info"]
    torch.testing.assert_close(rollout["agents", "cost"], info["collisions"] + info[metric])
    assert info[metric].sum() > 0


def test_formation_cost_counts_an_agent_past_the_boundary_once() -> None:
    scenario = make_scenario("formation", n_agents=3, boundary=1.0, agent_size=0.1)
    world = scenario.make_world(num_envs=1)
    scenario.reset_world(world, np.arange(1), np.random.default_rng(0))
    world.pos[0, :3] = [[0.95, 0.95], [0.0, 0.0], [-0.5, 0.0]]  # agent 0 past two walls
    world.state_changed()
    np.testing.assert_array_equal(scenario.cost(world), [[1.0, 0.0, 0.0]])


def test_uav_cost_counts_a_uav_resting_on_the_ground() -> None:
    sim = ParticleSimulator("uav", num_envs=1, seed=0, n_agents=3)
    sim.reset()
    world = sim.world
    world.pos[0, 0, 2] = world.entities.size[0]  # UAV 0 just above the floor, falling
    world.vel[0, 0] = [0.0, 0.0, -1.0]
    world.state_changed()
    sim.step(np.zeros((1, 3, 2)))
    observed = sim.observe(constraints=False)
    assert observed.info["ground_contact"][0, 0] == 1.0
    assert observed.cost[0, 0] == observed.info["collisions"][0, 0] + 1.0


@pytest.mark.parametrize("group_map", ["teams", "all_in_one"])
def test_root_cost_sums_every_agent_of_every_group(group_map: str) -> None:
    scenario, kwargs = NO_VIOLATIONS["tag"]
    layout = "common" if group_map == "all_in_one" else "mpe"  # one layout for one group
    env = ParticleEnv(
        scenario, num_envs=8, seed=0, group_map=group_map, observation_layout=layout, **kwargs
    )
    rollout = random_rollout(env)["next"]
    per_agent = torch.cat([rollout[group, "cost"] for group in env.group_map], dim=-2)
    assert per_agent.shape[-2] == env.n_agents
    torch.testing.assert_close(rollout["cost"], per_agent.sum(dim=-2))
    if group_map == "teams":
        assert set(env.group_map) == {"adversary", "agent"}
        assert rollout["adversary", "cost"].sum() > 0 and rollout["agent", "cost"].sum() > 0


@pytest.mark.parametrize("case", list(PENALISED))
def test_zero_collision_penalty_removes_the_collisions_from_the_reward_only(case: str) -> None:
    scenario, kwargs, _ = PENALISED[case]
    rewards, costs = {}, {}
    for penalty in (0.0, 1.0, 2.0):
        reward, cost, _ = simulate(scenario, collision_penalty=penalty, **kwargs)
        rewards[penalty], costs[penalty] = np.stack(reward), np.stack(cost)
    np.testing.assert_array_equal(costs[0.0], costs[1.0])
    np.testing.assert_array_equal(costs[0.0], costs[2.0])
    term = rewards[0.0] - rewards[1.0]  # what one unit of penalty takes off the reward
    np.testing.assert_allclose(rewards[0.0] - rewards[2.0], 2.0 * term, atol=1e-12)
    assert (term[costs[0.0] == 0] == 0).all()  # no collision, no penalty
    assert (term > 0).any() and (term >= 0).all()


def test_navigation_collision_penalty_weighs_each_collision() -> None:
    reward_0, cost, infos = simulate("navigation", n_agents=6, collision_penalty=0.0)
    reward_3, _, _ = simulate("navigation", n_agents=6, collision_penalty=3.0)
    collisions = np.stack([info["collisions"] for info in infos])
    np.testing.assert_allclose(np.stack(reward_3), np.stack(reward_0) - 0.5 * 3.0 * collisions)
    np.testing.assert_array_equal(np.stack(cost), collisions)


@pytest.mark.parametrize("case", list(PENALISED))
def test_collision_penalty_defaults(case: str) -> None:
    scenario, _, default = PENALISED[case]
    assert make_scenario(scenario).collision_penalty == default


@pytest.mark.parametrize("case", list(PENALISED))
def test_negative_collision_penalty_is_refused_naming_it(case: str) -> None:
    scenario, _, _ = PENALISED[case]
    with pytest.raises(ValueError, match="collision_penalty must be non-negative, got -1"):
        make_scenario(scenario, collision_penalty=-1.0)


def test_cost_is_zero_at_reset_even_in_overlapping_worlds() -> None:
    env = ParticleEnv("navigation", num_envs=64, n_agents=6, seed=0)  # mpe2's overlapping starts
    td = env.reset()
    assert td["agents", "info", "collisions"].sum() > 0
    assert not td["agents", "cost"].any() and not td["cost"].any()


def test_a_reset_zeroes_the_cost_of_the_reset_worlds_only() -> None:
    sim = ParticleSimulator("navigation", num_envs=4, seed=0, n_agents=6)
    sim.reset()
    sim.step(np.zeros((4, 6, 2)))
    sim.reset(np.array([1]))
    sim.world.pos[:, :6] = 0.0  # every agent on top of the 5 others
    sim.world.state_changed()
    np.testing.assert_array_equal(sim.observe().cost.sum(axis=1), [30.0, 0.0, 30.0, 30.0])


@pytest.mark.parametrize("constraints", [True, False])
@pytest.mark.parametrize("case", ["navigation", "obstacles", "formation", "uav", "tag", "unicycle"])
def test_env_specs_hold_with_the_cost(case: str, constraints: bool) -> None:
    env = ParticleEnv(case, num_envs=3, seed=0, constraints=constraints)
    check_env_specs(env)
    spec = env.observation_spec
    assert spec["cost"].shape == (3, 1) and spec["cost"].dtype == torch.float32
    for group, shape in env._group_shapes.items():
        assert spec[group, "cost"].shape == (*shape, 1)
        assert spec[group, "cost"].dtype == torch.float32


def test_pettingzoo_infos_carry_each_agents_cost() -> None:
    env = parallel_env("navigation", n_agents=6, max_steps=25)
    _, infos = env.reset(seed=0)
    assert all(info["cost"] == 0.0 for info in infos.values())
    rng = np.random.default_rng(0)
    seen = 0.0
    while env.agents:
        actions = {agent: rng.uniform(-1, 1, 2).astype(np.float32) for agent in env.agents}
        _, _, _, _, infos = env.step(actions)
        for info in infos.values():
            assert isinstance(info["cost"], float)
            assert info["cost"] == info["collisions"]
            seen += info["cost"]
    assert seen > 0


def test_pettingzoo_api_test_passes_with_the_cost() -> None:
    parallel_api_test(parallel_env("formation", boundary=1.0, n_obstacles=2), num_cycles=30)
    parallel_api_test(parallel_env("tag", constraints=False), num_cycles=30)


def test_safety_transform_passes_the_cost_through() -> None:
    layer = SafetyLayer(AnalyticConstraintModel(), margin=0.1)
    safe = TransformedEnv(
        ParticleEnv("navigation", num_envs=8, n_agents=6, seed=0), SafetyTransform(layer)
    )
    base = ParticleEnv("navigation", num_envs=8, n_agents=6, seed=0)
    assert safe.observation_spec["cost"] == base.observation_spec["cost"]
    assert safe.observation_spec["agents", "cost"] == base.observation_spec["agents", "cost"]
    rollout = random_rollout(safe, steps=10)  # holds the executed actions
    td = base.reset()
    torch.testing.assert_close(td["cost"], rollout["cost"][:, 0])
    for t in range(10):
        td["agents", "action"] = rollout["agents", "action"][:, t]
        td = base.step(td)["next"]
        torch.testing.assert_close(td["agents", "cost"], rollout["next", "agents", "cost"][:, t])
        torch.testing.assert_close(td["cost"], rollout["next", "cost"][:, t])
