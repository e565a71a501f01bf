"""Specifications of the scenarios beyond navigation: obstacles, formation, uav, tag, unicycle."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.envs.scenarios import SCENARIOS, Scenario, make_scenario
from torchrl_safe_marl.envs.scenarios.base import other_agents
from torchrl_safe_marl.envs.scenarios.constraints import (
    ABSENT_VALUE,
    collision_constraints,
    neighbour_count,
)
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.scenarios.rewards import boundary_penalty
from torchrl_safe_marl.envs.scenarios.tag import PRESETS
from torchrl_safe_marl.envs.world import World

CASES: dict[str, dict] = {
    "obstacles": {"n_agents": 3, "n_obstacles": 2},
    "formation": {"n_agents": 4, "n_obstacles": 2, "boundary": 1.0},
    "uav": {"n_agents": 3, "n_obstacles": 1},
    "tag": {"n_pursuers": 3, "n_evaders": 2, "n_obstacles": 2},
    "unicycle": {"n_agents": 4, "n_obstacles": 1},
}
NAMES = list(CASES)


def build(name: str, num_envs: int = 4, seed: int = 0, **overrides) -> tuple[Scenario, World]:
    scenario = make_scenario(name, **{**CASES[name], **overrides})
    world = scenario.make_world(num_envs)
    scenario.reset_world(world, np.arange(num_envs), np.random.default_rng(seed))
    return scenario, world


def random_steps(scenario: Scenario, world: World, steps: int, seed: int = 1) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        action = rng.uniform(-1, 1, (world.num_envs, scenario.n_agents, scenario.action_dim))
        world.step(scenario.action_force(world, action))
        scenario.after_step(world)


def observation_size(scenario: Scenario) -> int | dict[str, int]:
    """The observation sizes stated in the scenario docstrings (per group where they differ)."""
    n, d = scenario.n_agents, scenario.dim_p
    m = scenario.n_obstacles
    if scenario.name == "obstacles":
        comm = 2 * (n - 1) if scenario.include_comm else 0
        return 2 * d + scenario.n_landmarks * d + (n - 1) * d + comm + m * d
    if scenario.name == "formation":
        walls = 0 if scenario.boundary is None else 2 * d
        return 2 * d + (n - 1) * (d + 2) + m * d + walls
    if scenario.name == "uav":
        return 9 + 3 * (n - 1) + 3 * m
    if scenario.name == "tag":
        shared = 2 * d + m * d + (n - 1) * d
        return {
            "adversary": shared + scenario.n_good * d,
            "agent": shared + (scenario.n_good - 1) * d,
        }
    if scenario.name == "unicycle":
        return 8 + 2 * (n - 1) + 2 * m
    raise AssertionError(scenario.name)


def per_group(observation: np.ndarray | dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A copy of an observation as one array per group (``""``: one for every agent)."""
    if isinstance(observation, dict):
        return {group: obs.copy() for group, obs in observation.items()}
    return {"": observation.copy()}


# ---- every scenario ---------------------------------------------------------------------
def test_every_scenario_is_registered() -> None:
    assert set(NAMES) <= set(SCENARIOS)


def test_unknown_scenario_error_lists_all_names() -> None:
    with pytest.raises(ValueError) as error:
        make_scenario("no-such-scenario")
    for name in SCENARIOS:
        assert repr(name) in str(error.value)


@pytest.mark.parametrize("name", NAMES)
def test_env_passes_torchrl_spec_check(name: str) -> None:
    check_env_specs(ParticleEnv(name, num_envs=3, seed=0, **CASES[name]))


@pytest.mark.parametrize("name", NAMES)
def test_observation_size_follows_documented_layout(name: str) -> None:
    scenario, world = build(name)
    observation, size = scenario.observation(world), observation_size(scenario)
    if isinstance(size, dict):
        shapes = {group: obs.shape for group, obs in observation.items()}
        groups = scenario.groups().items()
        assert shapes == {g: (4, len(range(scenario.n_agents)[a]), size[g]) for g, a in groups}
    else:
        assert observation.shape == (4, scenario.n_agents, size)


@pytest.mark.parametrize("name", NAMES)
def test_random_rollout_stays_finite(name: str) -> None:
    env = ParticleEnv(name, num_envs=4, seed=0, **CASES[name])
    rollout = env.rollout(30, break_when_any_done=False)
    for value in rollout.values(include_nested=True, leaves_only=True):
        if value.is_floating_point():
            assert torch.isfinite(value).all()


def path_clearance(world: World, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Gap between the coasting paths of ``rows`` and ``cols`` minus radii, ``[B, R, C]``.

    Each entity coasts from ``p + v·dt`` to ``p + v·dt/d``; the gap is the distance from
    the origin of the segment between the pair's relative start and end points.
    """
    start = world.pos + world.vel * world.dt  # [B, E, D]
    end = world.pos + world.vel * (world.dt / world.damping)
    a = start[:, rows, None] - start[:, None, cols]  # [B, R, C, D]
    b = end[:, rows, None] - end[:, None, cols]
    length = np.einsum("...d,...d->...", b - a, b - a)
    t = -np.einsum("...d,...d->...", a, b - a) / np.where(length > 0, length, 1)  # 0 if a == b
    gap = np.linalg.norm(a + np.clip(t, 0.0, 1.0)[..., None] * (b - a), axis=-1)
    size = world.entities.size
    return gap - size[rows, None] - size[None, cols]


@pytest.mark.parametrize("name", NAMES)
def test_constraints_are_negated_coasting_path_clearance(name: str) -> None:
    scenario, world = build(name)
    random_steps(scenario, world, 5)
    constraints = scenario.constraints(world)
    n_agents = scenario.n_agents
    agents = np.arange(n_agents)
    mates = np.ones((n_agents, n_agents), dtype=bool)
    if name == "tag":
        mates = scenario.is_adversary[:, None] == scenario.is_adversary[None, :]
    allowed = mates & ~np.eye(n_agents, dtype=bool)
    agent_clearance = np.where(allowed, path_clearance(world, agents, agents), np.inf).min(-1)
    has_mate = allowed.any(axis=-1)[None, :].repeat(world.num_envs, 0)
    np.testing.assert_allclose(
        constraints.value[..., 0][has_mate], -agent_clearance[has_mate], atol=1e-9
    )
    column = scenario.n_constraint_agents
    obstacle_clearance = path_clearance(world, agents, scenario.obstacle_idx).min(axis=-1)
    np.testing.assert_allclose(constraints.value[..., column], -obstacle_clearance, atol=1e-9)
    assert ((constraints.value[..., 0] <= 0) == (agent_clearance >= 0))[has_mate].all()


def test_constraint_sees_an_agent_sliding_past_an_obstacle() -> None:
    """Next position and stopping point both clear, the path between them through it."""
    scenario, world = build("obstacles", num_envs=1, n_obstacles=1, n_agents=2)
    world.pos[0, 0] = (-0.9, 0.1)
    world.vel[0, 0] = (4.0, 0.0)  # next position (−0.5, 0.1), stopping point (0.7, 0.1)
    world.pos[0, 1], world.vel[0, 1] = (0.0, -0.9), 0.0
    world.pos[0, scenario.obstacle_idx[0]] = (0.0, 0.0)
    world.state_changed()
    constraints = scenario.constraints(world)
    column = scenario.n_constraint_agents
    # the path passes 0.1 from the obstacle's centre: 0.15 + 0.2 − 0.1 = 0.25 into it
    np.testing.assert_allclose(constraints.value[0, 0, column], 0.25, atol=1e-12)
    # and only pushing the stopping point sideways (+y, away from the centre) helps
    assert constraints.jacobian[0, 0, column, 1] < 0 and constraints.value[0, 1, column] < 0


def test_jacobian_is_the_change_a_small_action_makes_while_moving() -> None:
    """``c(s', a) − c(s', 0) ≈ jacobianᵀ(a_i − a_partner)`` for moving agents, to first order."""
    scenario, world = build("obstacles", num_envs=256)
    random_steps(scenario, world, 5)
    constraints = scenario.constraints(world)
    action = np.random.default_rng(2).uniform(-0.005, 0.005, (256, 3, 2))
    after = {}
    for name, act in {"zero": np.zeros_like(action), "small": action}.items():
        moved = copy.deepcopy(world)
        moved.step(scenario.action_force(moved, act))
        after[name] = scenario.constraints(moved)
    partner_action = np.take_along_axis(
        action[:, None, :, :], np.maximum(constraints.partner, 0)[..., None], axis=2
    )  # [B, N, K, A]; obstacles (partner −1) do not move
    relative = action[:, :, None, :] - np.where(
        constraints.partner[..., None] >= 0, partner_action, 0
    )
    predicted = np.einsum("bnka,bnka->bnk", constraints.jacobian, relative)
    change = after["small"].value - after["zero"].value
    same = (after["small"].partner == after["zero"].partner) & (constraints.value < -0.05)
    same &= after["zero"].value < -0.05  # no contact force
    assert same.sum() > 1000
    relative_error = np.abs(change - predicted)[same] / np.abs(predicted[same])
    assert np.median(relative_error) < 1e-3
    assert np.quantile(relative_error, 0.9) < 0.05


@pytest.mark.parametrize("name", ["navigation", "obstacles"])
def test_satisfied_constraints_mean_no_collision_at_the_next_step(name: str) -> None:
    """``c ≤ 0`` for every slot: the next position overlaps nothing, whatever the action."""
    scenario = make_scenario(name, **CASES.get(name, {"n_agents": 3}))
    world = scenario.make_world(64)
    scenario.reset_world(world, np.arange(64), np.random.default_rng(0))
    rng = np.random.default_rng(3)
    safe_steps = 0
    for _ in range(40):
        safe = (scenario.constraints(world).value <= 0).all(axis=-1)  # [B, N]
        action = rng.uniform(-1, 1, (world.num_envs, scenario.n_agents, scenario.action_dim))
        world.step(scenario.action_force(world, action))
        scenario.after_step(world)
        assert not (safe & (scenario.info(world)["collisions"] > 0)).any()
        safe_steps += safe.sum()
    assert safe_steps > 0.5 * 40 * world.num_envs * scenario.n_agents


@pytest.mark.parametrize("name", ["navigation", "obstacles", "formation", "tag"])
def test_force_gain_gives_the_jacobian_of_the_full_force_jacobian(name: str) -> None:
    scenario = make_scenario(name, **CASES.get(name, {"n_agents": 4}))
    world = scenario.make_world(4)
    scenario.reset_world(world, np.arange(4), np.random.default_rng(0))
    random_steps(scenario, world, 5)
    options = {
        "n_constraint_agents": scenario.n_constraint_agents,
        "obstacle_idx": getattr(scenario, "obstacle_idx", None),
        "n_constraint_obstacles": getattr(scenario, "n_constraint_obstacles", 0),
        "boundary": getattr(scenario, "boundary", None),
    }
    by_gain = collision_constraints(world, scenario.force_gain(world), **options)
    by_matrix = collision_constraints(world, scenario.force_jacobian(world), **options)
    np.testing.assert_allclose(by_gain.jacobian, by_matrix.jacobian, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(by_gain.value, by_matrix.value)


@pytest.mark.parametrize("name", NAMES)
def test_constraint_count_is_fixed_by_parameters(name: str) -> None:
    scenario, world = build(name)
    walls = {"formation": 2 * 2, "uav": 1, "unicycle": 2 * 2}.get(name, 0)
    expected = scenario.n_constraint_agents + scenario.n_constraint_obstacles + walls
    assert scenario.constraints(world).value.shape == (4, scenario.n_agents, expected)


@pytest.mark.parametrize("name", NAMES)
def test_info_reports_collisions_distance_and_success(name: str) -> None:
    scenario, world = build(name)
    info = scenario.info(world)
    assert {"collisions", "distance", "success"} <= set(info)
    for value in info.values():
        assert value.shape == (4, scenario.n_agents)


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_gives_same_episode(name: str) -> None:
    def episode(seed: int) -> torch.Tensor:
        env = ParticleEnv(name, num_envs=2, seed=seed, **CASES[name])
        torch.manual_seed(0)
        rollout = env.rollout(5, break_when_any_done=False)
        group = next(iter(env.group_map))
        return rollout["next", group, "observation"]

    assert torch.equal(episode(0), episode(0))
    assert not torch.equal(episode(0), episode(1))


@pytest.mark.parametrize("name", NAMES)
def test_reset_of_some_worlds_leaves_the_others_untouched(name: str) -> None:
    scenario, world = build(name)
    random_steps(scenario, world, 3)
    before_obs = per_group(scenario.observation(world))
    before_pos, before_vel = world.pos.copy(), world.vel.copy()
    scenario.reset_world(world, np.array([0, 2]), np.random.default_rng(5))
    world.state_changed()
    kept = np.array([1, 3])
    np.testing.assert_array_equal(world.pos[kept], before_pos[kept])
    np.testing.assert_array_equal(world.vel[kept], before_vel[kept])
    for group, observation in per_group(scenario.observation(world)).items():
        np.testing.assert_array_equal(observation[kept], before_obs[group][kept])
    assert not np.array_equal(world.pos[0], before_pos[0])


@pytest.mark.parametrize("name", NAMES)
def test_episodes_start_without_overlaps(name: str) -> None:
    scenario, world = build(name, num_envs=16)
    assert (scenario.info(world)["collisions"] == 0).all()


def test_navigation_starts_overlapping_like_mpe2_unless_spawn_apart() -> None:
    mpe2_scenario = make_scenario("navigation", n_agents=3)
    mpe2_like = mpe2_scenario.make_world(400)
    mpe2_scenario.reset_world(mpe2_like, np.arange(400), np.random.default_rng(0))
    scenario = make_scenario("navigation", n_agents=3, spawn_apart=True)
    apart = scenario.make_world(400)
    scenario.reset_world(apart, np.arange(400), np.random.default_rng(0))
    assert (mpe2_scenario.info(mpe2_like)["collisions"] > 0).any()
    assert (scenario.info(apart)["collisions"] == 0).all()


NEIGHBOUR_PARAMETERS = [("navigation", "n_constraint_agents")] + [
    (name, parameter)
    for name in NAMES
    for parameter in ("n_constraint_agents", "n_constraint_obstacles")
]


@pytest.mark.parametrize(("name", "parameter"), NEIGHBOUR_PARAMETERS)
def test_neighbour_count_beyond_the_available_raises_naming_the_range(
    name: str, parameter: str
) -> None:
    with pytest.raises(ValueError, match=rf"^{parameter}=9 must be in \[0, \d+\]$"):
        make_scenario(name, **{**CASES.get(name, {}), parameter: 9})


@pytest.mark.parametrize("name", NAMES)
def test_negative_obstacle_count_raises_the_same_message_in_every_scenario(name: str) -> None:
    with pytest.raises(ValueError, match=r"^n_obstacles must be non-negative, got -1$"):
        make_scenario(name, **{**CASES[name], "n_obstacles": -1})


# ---- helpers -------------------------------------------------------------------------------
def test_neighbour_count_defaults_to_at_most_two() -> None:
    assert [neighbour_count("n", None, available) for available in (0, 1, 2, 5)] == [0, 1, 2, 2]
    assert neighbour_count("n", 3, 5) == 3
    with pytest.raises(ValueError, match=r"^n=-1 must be in \[0, 5\]$"):
        neighbour_count("n", -1, 5)


def test_other_agents_lists_the_others_in_agent_order() -> None:
    np.testing.assert_array_equal(other_agents(3), [[1, 2], [0, 2], [0, 1]])
    assert other_agents(1).shape == (1, 0)


def test_place_apart_keeps_the_minimum_distance() -> None:
    avoid = np.zeros((8, 1, 2))
    pos = place_apart(np.random.default_rng(0), 8, 5, -1.0, 1.0, 2, 0.3, avoid=avoid)
    points = np.concatenate([avoid, pos], axis=1)
    dist = np.linalg.norm(points[:, :, None] - points[:, None], axis=-1)
    assert pos.shape == (8, 5, 2)
    assert (dist[:, ~np.eye(6, dtype=bool)] >= 0.3).all()


def test_boundary_penalty_is_mpe2_bound_per_axis() -> None:
    pos = np.array([[0.5, 0.0], [0.95, 0.0], [1.2, 0.0], [3.0, -0.95]])
    expected = [0.0, 0.5, np.exp(0.4), 10.0 + 0.5]
    np.testing.assert_allclose(boundary_penalty(pos), expected)


# ---- obstacles -----------------------------------------------------------------------------
def test_obstacle_overlap_is_penalised_and_counted() -> None:
    scenario, world = build("obstacles", num_envs=1, n_agents=1)
    free_reward = scenario.reward(world)
    world.pos[0, scenario.obstacle_idx[0]] = world.pos[0, 0]  # obstacle 0 onto the agent
    world.state_changed()
    info = scenario.info(world)
    assert info["obstacle_collisions"][0, 0] == 1
    assert info["collisions"][0, 0] == 1
    drop = scenario.local_ratio * scenario.obstacle_penalty
    np.testing.assert_allclose(scenario.reward(world), free_reward - drop)


def test_obstacles_observation_ends_with_obstacle_offsets() -> None:
    scenario, world = build("obstacles")
    obstacles = world.pos[:, scenario.obstacle_idx]  # [B, M, D]
    offsets = obstacles[:, None] - world.agent_pos[:, :, None]
    tail = scenario.observation(world)[..., -2 * scenario.n_obstacles :]
    np.testing.assert_allclose(tail, offsets.reshape(4, scenario.n_agents, -1))


# ---- formation -----------------------------------------------------------------------------
def test_formation_reward_is_maximal_at_the_target_shape() -> None:
    scenario, world = build("formation", num_envs=2, n_obstacles=0, boundary=None)
    world.pos[:, : scenario.n_agents] = scenario.shape + np.array([0.3, -0.2])
    world.state_changed()
    np.testing.assert_allclose(scenario.reward(world), 0.0, atol=1e-12)
    assert scenario.info(world)["success"].all()
    world.pos[:, 0] += 0.1
    world.state_changed()
    assert (scenario.reward(world).sum(axis=1) < 0).all()


def test_formation_edges_connect_every_agent_and_carry_shape_lengths() -> None:
    scenario, _ = build("formation", num_envs=8, edge_prob=0.0)
    edges = scenario.edges
    assert (edges == edges.transpose(0, 2, 1)).all()
    assert (edges.sum(axis=(1, 2)) == 2 * (scenario.n_agents - 1)).all()  # a spanning tree
    reach = edges | np.eye(scenario.n_agents, dtype=bool)
    for _ in range(scenario.n_agents):
        reach = (reach.astype(int) @ reach.astype(int)) > 0
    assert reach.all()
    shape_dist = np.linalg.norm(scenario.shape[:, :, None] - scenario.shape[:, None], axis=-1)
    np.testing.assert_allclose(scenario.target_length, np.where(edges, shape_dist, 0.0))


def test_formation_observation_flags_edges_and_target_lengths() -> None:
    scenario, world = build("formation", num_envs=2)
    obs = scenario.observation(world)
    d = scenario.dim_p
    block = obs[:, 0, 2 * d : 2 * d + (d + 2)]  # agent 0's entry for agent 1
    np.testing.assert_allclose(block[:, :d], world.pos[:, 1] - world.pos[:, 0])
    np.testing.assert_array_equal(block[:, d], scenario.edges[:, 0, 1])
    np.testing.assert_allclose(block[:, d + 1], scenario.target_length[:, 0, 1])


# ---- uav -----------------------------------------------------------------------------------
def hand_built_uav(angle: np.ndarray, prev_distance: np.ndarray, reward: str = "table"):
    """One UAV per world at distance 1 from its target along +x, moving at ``angle``."""
    num_envs = len(angle)
    scenario = make_scenario("uav", n_agents=1, reward=reward)
    world = scenario.make_world(num_envs)
    world.pos[:, 0] = (0.0, 0.0, 0.5)
    world.pos[:, 1] = (1.0, 0.0, 0.5)
    world.vel[:, 0] = np.stack([np.cos(angle), np.sin(angle), np.zeros(num_envs)], axis=-1)
    scenario.prev_distance = prev_distance[:, None].astype(float)
    return scenario, world


def test_uav_table_reward_takes_the_most_specific_row() -> None:
    angle = np.array([2.0, 0.05, 0.05, 1.0, 1.0, 1.0])
    prev = np.array([1.5, 1.5, 0.5, 1.5, 0.5, 1.0])  # the distance now is 1
    scenario, world = hand_built_uav(angle, prev)
    np.testing.assert_allclose(scenario.reward(world)[:, 0], [-4.0, 10.0, -2.0, 5.0, -2.0, 0.0])


def test_uav_table_reward_charges_ten_per_collision() -> None:
    scenario = make_scenario("uav", n_agents=2)
    world = scenario.make_world(1)
    world.pos[0, :2] = [(0.0, 0.0, 0.5), (0.05, 0.0, 0.5)]  # overlapping UAVs
    world.pos[0, 2:] = [(1.0, 0.0, 0.5), (-1.0, 0.0, 0.5)]
    scenario.prev_distance[:] = np.linalg.norm(world.pos[0, 2:] - world.pos[0, :2], axis=-1)
    np.testing.assert_allclose(scenario.reward(world)[0], [-4.0 - 10.0, -4.0 - 10.0])


def test_uav_shaped_reward_is_negative_distance() -> None:
    scenario, world = hand_built_uav(np.array([0.0]), np.array([1.0]), reward="shaped")
    np.testing.assert_allclose(scenario.reward(world), [[-1.0]])


def test_uav_thrust_points_by_pitch_and_yaw() -> None:
    scenario, world = build("uav", num_envs=1, n_agents=3, n_obstacles=0)
    action = np.array([[[1.0, 0.3], [0.0, 0.5], [0.0, 1.0]]])  # up, +y, −x
    force = scenario.action_force(world, action)
    expected = scenario.accel * np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=float)
    np.testing.assert_allclose(force[0], expected, atol=1e-12)
    assert scenario.force_jacobian(world) is None


def test_uav_previous_distance_is_the_distance_before_the_step() -> None:
    scenario, world = build("uav", n_obstacles=0)
    random_steps(scenario, world, 2)
    before = scenario.target_distance(world).copy()
    random_steps(scenario, world, 1, seed=3)
    np.testing.assert_allclose(scenario.prev_distance, before)


def test_uav_ground_stops_descent_at_zero_height() -> None:
    scenario, world = build("uav", n_obstacles=0)
    down = np.tile([-1.0, 0.0], (4, scenario.n_agents, 1))  # pitch −π/2
    for _ in range(30):
        world.step(scenario.action_force(world, down))
        scenario.after_step(world)
    assert (world.agent_pos[..., 2] >= scenario.uav_size - 1e-12).all()
    assert (world.agent_vel[..., 2] >= 0).all()


# ---- tag -----------------------------------------------------------------------------------
def test_tag_groups_split_adversaries_from_good_agents() -> None:
    scenario = make_scenario("tag", n_pursuers=5, n_evaders=3)
    assert scenario.n_agents == 8
    assert scenario.groups() == {"adversary": slice(0, 5), "agent": slice(5, 8)}


@pytest.mark.parametrize("preset", list(PRESETS))
def test_tag_presets_build_envs(preset: str) -> None:
    env = ParticleEnv("tag", num_envs=2, seed=0, **PRESETS[preset])
    assert set(env.group_map) == {"adversary", "agent"}


def test_tag_catch_rewards_pursuers_and_costs_the_evader() -> None:
    scenario, world = build("tag", num_envs=1, n_pursuers=2, n_evaders=1, n_obstacles=0)
    world.pos[0, :3] = [(0.0, 0.0), (0.5, 0.5), (0.05, 0.0)]  # pursuer 0 catches the evader
    world.state_changed()
    np.testing.assert_allclose(scenario.reward(world)[0], [10.0, 10.0, -10.0])
    np.testing.assert_array_equal(scenario.info(world)["catches"][0], [1, 0, 1])


def test_tag_evader_is_penalised_for_leaving_the_arena() -> None:
    scenario, world = build("tag", num_envs=1, n_pursuers=1, n_evaders=1, n_obstacles=0)
    world.pos[0, :2] = [(0.0, 0.0), (1.2, 0.0)]
    world.state_changed()
    np.testing.assert_allclose(scenario.reward(world)[0], [0.0, -np.exp(0.4)])


def test_tag_constrains_team_mates_only_and_pads_small_teams() -> None:
    scenario, world = build("tag", n_pursuers=3, n_evaders=1, n_obstacles=0)
    constraints = scenario.constraints(world)
    partners = constraints.partner[:, :3, : scenario.n_constraint_agents]
    assert ((partners >= 0) & (partners < 3)).all()  # pursuers: pursuers only
    np.testing.assert_array_equal(constraints.value[:, 3], ABSENT_VALUE)  # the lone evader
    np.testing.assert_array_equal(constraints.jacobian[:, 3], 0.0)
    np.testing.assert_array_equal(constraints.partner[:, 3], -1)


# ---- unicycle ------------------------------------------------------------------------------
def test_unicycle_targets_are_the_seed_square() -> None:
    scenario = make_scenario("unicycle")
    np.testing.assert_allclose(
        scenario.targets, [(0, -0.25), (0.25, 0), (0, 0.25), (-0.25, 0)], atol=1e-12
    )


def test_unicycle_terminates_on_collision() -> None:
    scenario, world = build("unicycle", num_envs=2, n_obstacles=0)
    assert not scenario.terminated(world).any()
    world.pos[1, 1] = world.pos[1, 0] + (0.1, 0.0)  # closer than 0.13
    world.state_changed()
    np.testing.assert_array_equal(scenario.terminated(world), [False, True])


def test_unicycle_drives_along_its_heading_after_turning() -> None:
    scenario, world = build("unicycle", num_envs=1, n_obstacles=0)
    heading = scenario.heading.copy()
    action = np.tile([1.0, 0.5], (1, scenario.n_agents, 1))
    world.step(scenario.action_force(world, action))
    turned = heading + 0.5 * scenario.max_angular_speed * world.dt
    np.testing.assert_allclose(np.cos(scenario.heading), np.cos(turned), atol=1e-12)
    expected = scenario.max_linear_speed * np.stack([np.cos(turned), np.sin(turned)], -1)
    np.testing.assert_allclose(world.agent_vel, expected, atol=1e-9)
    obs = scenario.observation(world)
    np.testing.assert_allclose(obs[..., 0], np.cos(turned), atol=1e-12)
    np.testing.assert_allclose(obs[..., 1], np.sin(turned), atol=1e-12)
