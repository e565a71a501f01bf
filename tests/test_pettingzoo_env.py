"""The PettingZoo adapter: the API test, rendering, TorchRL's PettingZooWrapper."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import parallel_env


def test_navigation_passes_parallel_api_test() -> None:
    parallel_api_test(parallel_env("navigation", n_agents=3), num_cycles=60)


def test_rgb_array_render_shows_the_agents() -> None:
    env = parallel_env("navigation", n_agents=3, render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (480, 480, 3) and image.dtype == np.uint8
    agent_blue = (image[..., 2] > 180) & (image[..., 0] < 120)
    assert agent_blue.sum() > 3 * 200  # three discs of agent colour


def test_torchrl_pettingzoo_wrapper_accepts_the_adapter() -> None:
    env = PettingZooWrapper(env=parallel_env("navigation", n_agents=3))
    check_env_specs(env)
    assert env.group_map == {"agent": ["agent_0", "agent_1", "agent_2"]}


def test_infos_carry_constraint_values() -> None:
    env = parallel_env("navigation", n_agents=4)
    _, infos = env.reset(seed=0)
    assert infos["agent_0"]["constraint"].shape == (2,)
    assert infos["agent_0"]["constraint_jacobian"].shape == (2, 2)


def test_infos_without_constraints_hold_only_the_metrics() -> None:
    env = parallel_env("navigation", n_agents=4, constraints=False)
    _, infos = env.reset(seed=0)
    assert set(infos["agent_0"]) == {"cost", "collisions", "distance", "success"}
    parallel_api_test(env, num_cycles=30)


def test_missing_action_raises_naming_the_agent() -> None:
    env = parallel_env("navigation", n_agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="agent_1"):
        env.step({"agent_0": np.zeros(2)})


def test_seeded_reset_reproduces_the_first_observation() -> None:
    env = parallel_env("navigation")
    first, _ = env.reset(seed=7)
    env.reset(seed=8)
    again, _ = env.reset(seed=7)
    np.testing.assert_array_equal(first["agent_0"], again["agent_0"])
