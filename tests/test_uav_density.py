"""The UAV arena at constant density, targets within reach of their start, ``reached``."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from app_config import CONF, compose_config

from torchrl_safe_marl.envs.groups import groups_of
from torchrl_safe_marl.envs.scenarios import make_scenario
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.scenarios.uav import UAV
from torchrl_safe_marl.envs.world import World
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.metrics import evaluate

FIXED_BOX = ((-1.0, -1.0, 0.1), (1.0, 1.0, 1.0))
FIXED_OBSTACLE_BOX = ((-0.9, -0.9, 0.0), (0.9, 0.9, 0.9))
DENSITY_OF_THE_FIXED_ARENA_AT_3 = 3 / (4 * (1 - 0.1))


def _reset(scenario: UAV, num_envs: int, seed: int = 0) -> World:
    world = scenario.make_world(num_envs)
    scenario.reset_world(world, np.arange(num_envs), np.random.default_rng(seed))
    return world


def _box_volume(box: tuple) -> float:
    low, high = np.asarray(box[0]), np.asarray(box[1])
    return float(np.prod(high - low))


def test_without_density_the_reset_draws_what_the_fixed_boxes_always_drew() -> None:
    scenario = UAV(n_agents=5, n_obstacles=2)
    world = _reset(scenario, num_envs=8, seed=3)
    rng = np.random.default_rng(3)
    uavs = place_apart(rng, 8, 5, *FIXED_BOX, 3, 0.2)
    targets = place_apart(rng, 8, 5, *FIXED_BOX, 3, 0.2)
    avoid = np.concatenate([uavs, targets], axis=1)
    obstacles = place_apart(rng, 8, 2, *FIXED_OBSTACLE_BOX, 3, 0.1 + 0.2, avoid=avoid)
    expected = np.concatenate([uavs, targets, obstacles], axis=1)
    assert np.array_equal(world.pos, expected)


def test_density_of_three_uavs_in_the_fixed_volume_gives_the_fixed_arena() -> None:
    scenario = UAV(n_agents=3, density=DENSITY_OF_THE_FIXED_ARENA_AT_3)
    np.testing.assert_allclose(scenario.box, FIXED_BOX, rtol=0, atol=1e-12)
    np.testing.assert_allclose(scenario.obstacle_box, FIXED_OBSTACLE_BOX, rtol=0, atol=1e-12)


@pytest.mark.parametrize("density", [0.2, DENSITY_OF_THE_FIXED_ARENA_AT_3, 3.0])
def test_box_of_24_uavs_has_volume_24_over_density(density: float) -> None:
    scenario = UAV(n_agents=24, density=density)
    assert _box_volume(scenario.box) == pytest.approx(24 / density, rel=1e-12)
    low, high = np.asarray(scenario.box[0]), np.asarray(scenario.box[1])
    assert low[2] == 0.1  # the floor stays where the UAVs rest
    sides = (high - low) / (np.asarray(FIXED_BOX[1]) - np.asarray(FIXED_BOX[0]))
    np.testing.assert_allclose(sides, scenario.scale)  # one factor on every axis


def test_obstacle_box_scales_by_the_same_factor_from_the_floor() -> None:
    scenario = UAV(n_agents=24, density=0.5)
    expected = np.asarray(FIXED_OBSTACLE_BOX) * scenario.scale
    np.testing.assert_allclose(scenario.obstacle_box, expected)


def test_uavs_and_targets_lie_in_the_scaled_box_and_reach_its_corners() -> None:
    scenario = UAV(n_agents=24, density=0.5)
    low, high = np.asarray(scenario.box[0]), np.asarray(scenario.box[1])
    positions = np.concatenate(
        [_reset(scenario, num_envs=100, seed=seed).pos[:, :48] for seed in range(3)]
    ).reshape(-1, 3)  # [300 · 48, 3]: UAVs and targets
    assert (positions >= low).all() and (positions <= high).all()
    tolerance = 0.02 * (high - low)
    assert (positions.min(0) - low < tolerance).all()
    assert (high - positions.max(0) < tolerance).all()


def test_obstacles_lie_in_the_scaled_obstacle_box() -> None:
    scenario = UAV(n_agents=24, n_obstacles=4, density=0.5)
    obstacles = _reset(scenario, num_envs=50).pos[:, 48:].reshape(-1, 3)
    low, high = np.asarray(scenario.obstacle_box[0]), np.asarray(scenario.obstacle_box[1])
    assert (obstacles >= low).all() and (obstacles <= high).all()
    assert (np.abs(obstacles[:, :2]) > 0.9).any()  # beyond the fixed obstacle box


@pytest.mark.parametrize("density", [None, 0.5])
def test_every_target_is_within_max_travel_of_its_start_on_each_axis(
    density: float | None,
) -> None:
    scenario = UAV(n_agents=24, density=density, max_travel=0.3)
    world = _reset(scenario, num_envs=100)
    starts, targets = world.pos[:, :24], world.pos[:, 24:48]  # [B, N, 3]
    assert (np.abs(targets - starts) <= 0.3).all()
    low, high = np.asarray(scenario.box[0]), np.asarray(scenario.box[1])
    assert (targets >= low).all() and (targets <= high).all()
    assert np.abs(targets - starts).max() > 0.25  # the whole ±max_travel box is drawn from


def test_reached_is_one_exactly_for_uavs_within_capture_radius() -> None:
    scenario = UAV(n_agents=4, capture_radius=0.1)
    world = _reset(scenario, num_envs=1)
    targets = world.pos[0, 4:8].copy()  # [N, 3]
    offsets = np.array([0.0, 0.099, 0.101, 0.5])  # along x, from each target
    world.pos[0, :4] = targets + offsets[:, None] * np.array([1.0, 0.0, 0.0])
    world.state_changed()
    info = scenario.info(world)
    assert info["reached"].tolist() == [[1.0, 1.0, 0.0, 0.0]]
    assert info["success"].tolist() == [[1.0, 1.0, 0.0, 0.0]]


def test_evaluation_reports_reach_and_success_rates_of_the_uavs() -> None:
    cfg = compose_config(["env=uav", "env.num_envs=4"])
    env = builders.build_env(cfg, seed=0)
    action_spec = env.full_action_spec

    def random_policy(td):
        return td.update(action_spec.rand())

    groups = dict.fromkeys(groups_of(env), {})
    stats = evaluate(env, random_policy, groups, cfg.env.max_steps)
    assert {"reach_rate", "success_rate"} <= set(stats)


@pytest.mark.parametrize("key", ["density", "max_travel"])
@pytest.mark.parametrize("value", [0, -1.0, math.nan, math.inf, "dense", [1.0]])
def test_bad_density_or_max_travel_is_a_one_line_error_naming_it(key: str, value) -> None:
    with pytest.raises(ValueError, match=rf"^{key} must be a positive number, got ") as error:
        make_scenario("uav", n_agents=3, **{key: value})
    assert "\n" not in str(error.value)
    assert repr(value) in str(error.value)


def test_density_with_a_uav_as_tall_as_the_arena_is_refused() -> None:
    with pytest.raises(ValueError, match="^uav_size must be below 1 with a density"):
        UAV(n_agents=3, uav_size=1.0, density=1.0)


def test_command_line_bad_density_is_one_config_error_line(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "torchrl_safe_marl.train", "env=uav", "env.density=-1"]
    command.append(f"hydra.run.dir={tmp_path}")
    result = subprocess.run(command, capture_output=True, text=True, cwd=CONF.parent, check=False)
    assert result.returncode == 1
    last_line = result.stderr.strip().splitlines()[-1]
    assert last_line == "config error: env: density must be a positive number, got -1"
    assert "Traceback" not in result.stderr
