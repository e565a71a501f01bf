"""Local observations: the nearest entities within a radius, in slots whose count is fixed."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv, parallel_env
from torchrl_safe_marl.envs.scenarios import Scenario, make_scenario
from torchrl_safe_marl.envs.scenarios.local_observation import (
    ARGMIN_ROUNDS_MAX_K,
    nearest_first,
    observed_slots,
)
from torchrl_safe_marl.envs.world import World

LOCAL = {"num_agent_neighbors": 3, "num_landmark_neighbors": 3}
SCENARIO_CASES = {
    "navigation": {},
    "obstacles": {"n_obstacles": 4},
    "uav": {"n_obstacles": 4},
}
OPTION_CASES = [
    {"num_agent_neighbors": 3, "num_landmark_neighbors": 2},
    {"num_agent_neighbors": 3, "num_landmark_neighbors": 2, "radius": 0.7},
    {"radius": 0.7},
    {"num_agent_neighbors": 9},  # more neighbours than other agents: padded
    {"num_landmark_neighbors": 1},
]


def build(name: str, n_agents: int, num_envs: int = 3, steps: int = 4, **options):
    scenario = make_scenario(name, n_agents=n_agents, **SCENARIO_CASES[name], **options)
    world = scenario.make_world(num_envs)
    scenario.reset_world(world, np.arange(num_envs), np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(steps):
        action = rng.uniform(-1, 1, (num_envs, scenario.n_agents, scenario.action_dim))
        world.step(scenario.action_force(world, action))
        scenario.after_step(world)
    return scenario, world


def reference_slots(
    distances: list[float], count: int | None, radius: float | None, knn_mode: str
) -> list[int | None]:
    """mpe2 ``observed_entity_slots`` for one agent, by Python sorting (stable)."""
    if count is None and radius is None:
        return list(range(len(distances)))
    order = sorted(range(len(distances)), key=distances.__getitem__)
    if radius is not None:
        order = [j for j in order if distances[j] <= radius]
    if count is not None:
        order = order[:count]
    if knn_mode == "masked":
        return [j if j in order else None for j in range(len(distances))]
    n_slots = len(distances) if count is None else count
    return order + [None] * (n_slots - len(order))


def reference_part(
    agent_pos: np.ndarray,
    entity_pos: np.ndarray,
    values: np.ndarray,
    count: int | None,
    radius: float | None,
    knn_mode: str,
) -> np.ndarray:
    """The observation part of one agent: ``values[e]`` in each slot, zeros if empty."""
    distances = [float(np.linalg.norm(p - agent_pos)) for p in entity_pos]
    slots = reference_slots(distances, count, radius, knn_mode)
    zeros = np.zeros(values.shape[-1])
    return np.concatenate([zeros if j is None else values[j] for j in slots] or [np.zeros(0)])


def reference_navigation(scenario: Scenario, world: World, **options) -> np.ndarray:
    """Navigation's (and obstacles') observation of every agent, one agent at a time."""
    knn_mode = options.get("knn_mode", "compact")
    radius = options.get("radius")
    n_agents = scenario.n_agents
    observations = []
    for b in range(world.num_envs):
        for i in range(n_agents):
            p_i = world.pos[b, i]
            others = [j for j in range(n_agents) if j != i]
            landmarks = world.pos[b, scenario.landmark_slice]
            landmark_count = options.get("num_landmark_neighbors")
            agent_count = options.get("num_agent_neighbors")
            parts = [
                world.vel[b, i],
                p_i,
                reference_part(p_i, landmarks, landmarks - p_i, landmark_count, radius, knn_mode),
                reference_part(
                    p_i,
                    world.pos[b, others],
                    world.pos[b, others] - p_i,
                    agent_count,
                    radius,
                    knn_mode,
                ),
                reference_part(
                    p_i,
                    world.pos[b, others],
                    np.zeros((n_agents - 1, 2)),
                    agent_count,
                    radius,
                    knn_mode,
                ),
            ]
            if scenario.name == "obstacles":
                obstacles = world.pos[b, scenario.obstacle_idx]
                parts.append(
                    reference_part(
                        p_i, obstacles, obstacles - p_i, landmark_count, radius, knn_mode
                    )
                )
            observations.append(np.concatenate(parts))
    return np.stack(observations).reshape(world.num_envs, n_agents, -1)


def reference_uav(scenario: Scenario, world: World, **options) -> np.ndarray:
    """The UAV observation of every UAV, one at a time, in absolute coordinates."""
    knn_mode = options.get("knn_mode", "compact")
    radius = options.get("radius")
    n_agents = scenario.n_agents
    observations = []
    for b in range(world.num_envs):
        for i in range(n_agents):
            p_i = world.pos[b, i]
            others = world.pos[b, [j for j in range(n_agents) if j != i]]
            obstacles = world.pos[b, scenario.obstacle_idx]
            parts = [
                p_i,
                world.vel[b, i],
                world.pos[b, n_agents + i],  # its own target, always
                reference_part(
                    p_i, others, others, options.get("num_agent_neighbors"), radius, knn_mode
                ),
                reference_part(
                    p_i,
                    obstacles,
                    obstacles,
                    options.get("num_landmark_neighbors"),
                    radius,
                    knn_mode,
                ),
            ]
            observations.append(np.concatenate(parts))
    return np.stack(observations).reshape(world.num_envs, n_agents, -1)


def reference_observation(scenario: Scenario, world: World, **options) -> np.ndarray:
    if scenario.name == "uav":
        return reference_uav(scenario, world, **options)
    return reference_navigation(scenario, world, **options)


# ---- size -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(SCENARIO_CASES))
def test_observation_size_does_not_depend_on_the_number_of_agents(name: str) -> None:
    sizes = set()
    for n_agents in (3, 10, 50):
        scenario, world = build(name, n_agents, num_envs=2, steps=1, **LOCAL)
        observation = scenario.observation(world)
        assert observation.shape[:2] == (2, n_agents)
        sizes.add(observation.shape[-1])
    assert len(sizes) == 1


@pytest.mark.parametrize("name", list(SCENARIO_CASES))
def test_full_observation_stays_the_default(name: str) -> None:
    scenario, world = build(name, 6)
    full = make_scenario(name, n_agents=6, **SCENARIO_CASES[name], knn_mode="masked")
    np.testing.assert_array_equal(full.observation(world), scenario.observation(world))
    np.testing.assert_allclose(
        scenario.observation(world), reference_observation(scenario, world), atol=1e-12
    )


# ---- which entities -----------------------------------------------------------------------
@pytest.mark.parametrize("knn_mode", ["compact", "masked"])
@pytest.mark.parametrize("options", OPTION_CASES, ids=str)
@pytest.mark.parametrize("name", list(SCENARIO_CASES))
def test_observed_entities_are_the_nearest_visible_ones(
    name: str, options: dict, knn_mode: str
) -> None:
    scenario, world = build(name, 7, knn_mode=knn_mode, **options)
    expected = reference_observation(scenario, world, knn_mode=knn_mode, **options)
    observation = scenario.observation(world)
    assert observation.shape == expected.shape
    np.testing.assert_allclose(observation, expected, atol=1e-12)


@pytest.mark.parametrize("name", list(SCENARIO_CASES))
def test_masked_mode_is_the_full_observation_with_unobserved_entities_zeroed(name: str) -> None:
    options = {"num_agent_neighbors": 2, "num_landmark_neighbors": 2, "radius": 0.9}
    scenario, world = build(name, 6, knn_mode="masked", **options)
    full = make_scenario(name, n_agents=6, **SCENARIO_CASES[name]).observation(world)
    masked = scenario.observation(world)
    assert masked.shape == full.shape
    zeroed = (masked == 0.0) & (full != 0.0)  # [B, N, O]
    assert zeroed.any()
    np.testing.assert_array_equal(masked[~zeroed], full[~zeroed])


def test_compact_slots_are_nearest_first_then_padding() -> None:
    distance = np.array([[[0.9, 0.2, 0.5, 0.1, 0.7]]])  # [B=1, N=1, M=5]
    slots = observed_slots(distance, 4, radius=0.6)
    np.testing.assert_array_equal(slots.index[0, 0, :3], [3, 1, 2])
    np.testing.assert_array_equal(slots.visible[0, 0], [True, True, True, False])


def test_masked_mask_marks_the_observed_entities_in_entity_order() -> None:
    distance = np.array([[[0.9, 0.2, 0.5, 0.1, 0.7]]])
    slots = observed_slots(distance, 2, knn_mode="masked")
    np.testing.assert_array_equal(slots.index[0, 0], np.arange(5))
    np.testing.assert_array_equal(slots.visible[0, 0], [False, True, False, True, False])
    within = observed_slots(distance, None, radius=0.6, knn_mode="masked")
    np.testing.assert_array_equal(within.visible[0, 0], [False, True, True, True, False])


def test_equal_distances_are_ordered_by_entity_index() -> None:
    scenario, world = build("navigation", 2, num_envs=1, steps=0, num_landmark_neighbors=2)
    world.pos[0, :2] = [(0.0, 0.0), (3.0, 3.0)]  # agents
    world.pos[0, 2:4] = [(0.0, 1.0), (1.0, 0.0)]  # landmarks, both at distance 1 of agent 0
    world.state_changed()
    landmarks = scenario.observation(world)[0, 0, 4:8].reshape(2, 2)
    np.testing.assert_array_equal(landmarks, [(0.0, 1.0), (1.0, 0.0)])


@pytest.mark.parametrize("k", [1, 3, ARGMIN_ROUNDS_MAX_K, ARGMIN_ROUNDS_MAX_K + 1, 12, 20])
def test_nearest_first_is_a_stable_sort_truncated_to_k(k: int) -> None:
    rng = np.random.default_rng(k)
    distance = rng.integers(0, 4, size=(5, 6, 12)).astype(float)  # many ties
    expected = np.argsort(distance, axis=-1, kind="stable")[..., :k]
    np.testing.assert_array_equal(nearest_first(distance, k), expected)


# ---- option checks ----------------------------------------------------------------------
BAD_OPTIONS = [
    ("num_agent_neighbors", 0),
    ("num_agent_neighbors", -2),
    ("num_agent_neighbors", 1.5),
    ("num_agent_neighbors", True),
    ("num_landmark_neighbors", 0),
    ("num_landmark_neighbors", "3"),
    ("radius", 0.0),
    ("radius", -1.0),
    ("radius", float("inf")),
    ("radius", float("nan")),
    ("radius", True),
    ("knn_mode", "sparse"),
]


@pytest.mark.parametrize("name", list(SCENARIO_CASES))
@pytest.mark.parametrize(("option", "value"), BAD_OPTIONS, ids=str)
def test_bad_option_raises_value_error_naming_it(name: str, option: str, value) -> None:
    with pytest.raises(ValueError, match=option) as error:
        make_scenario(name, n_agents=3, **{option: value})
    assert repr(value) in str(error.value)


# ---- envs -------------------------------------------------------------------------------
def test_particle_env_with_local_observations_passes_torchrl_spec_check() -> None:
    env = ParticleEnv("navigation", num_envs=4, n_agents=10, **LOCAL)
    check_env_specs(env)
    observation = env.reset()["agents", "observation"]
    assert observation.shape == (4, 10, 2 + 2 + 3 * 2 + 3 * 2 + 3 * 2)


def test_pettingzoo_adapter_with_local_observations_passes_parallel_api_test() -> None:
    env = parallel_env("navigation", n_agents=6, num_agent_neighbors=2, radius=0.8)
    parallel_api_test(env, num_cycles=30)
    observation, _ = env.reset(seed=0)
    assert observation["agent_0"].shape == (2 + 2 + 6 * 2 + 2 * 2 + 2 * 2,)
