"""An observation's parts laid out the same way at every size."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_safe_marl.envs import ParticleSimulator
from torchrl_safe_marl.envs.scenarios import observation_array
from torchrl_safe_marl.envs.scenarios.base import other_agents
from torchrl_safe_marl.envs.scenarios.observation_array import Offsets


def _batch_last(values: np.ndarray) -> np.ndarray:
    """``values`` ``[B, M, D]`` as the world holds its state: a view of ``[M, D, B]``."""
    return np.ascontiguousarray(values.transpose(1, 2, 0)).transpose(2, 0, 1)


@pytest.mark.parametrize("dim_p", [2, 3])
def test_in_place_and_concatenated_layouts_are_bitwise_equal(
    dim_p: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(0)
    num_envs, n_agents, n_marks = 7, 5, 4
    pos = _batch_last(rng.normal(size=(num_envs, n_agents, dim_p)))
    marks = _batch_last(rng.normal(size=(num_envs, n_marks, dim_p)))
    parts = [
        pos,
        Offsets(marks, pos),
        Offsets(pos, pos, other_agents(n_agents)),
        np.zeros((num_envs, n_agents, 3)),
    ]
    layouts = {}
    for name, threshold in (("concatenated", 10**9), ("in_place", 0)):
        monkeypatch.setattr(observation_array, "DIRECT_WRITE_MIN_SIZE", threshold)
        layouts[name] = observation_array.observation_array(parts)
    assert layouts["in_place"].dtype == np.float32
    assert layouts["in_place"].shape == (
        num_envs,
        n_agents,
        dim_p * (1 + n_marks + n_agents - 1) + 3,
    )
    np.testing.assert_array_equal(layouts["in_place"], layouts["concatenated"])
    # the definition: agent i's slot j holds p_{others[i, j]} − p_i, rounded once
    others = other_agents(n_agents)
    start = dim_p * (1 + n_marks)
    for i in range(n_agents):
        expected = (pos[:, others[i]] - pos[:, i : i + 1]).reshape(num_envs, -1)
        got = layouts["in_place"][:, i, start : start + dim_p * (n_agents - 1)]
        np.testing.assert_array_equal(got, expected.astype(np.float32))


@pytest.mark.parametrize(
    ("scenario", "options"),
    [("navigation", {}), ("obstacles", {}), ("navigation", {"num_agent_neighbors": 3})],
)
def test_a_large_world_observes_what_a_small_one_does(scenario: str, options: dict) -> None:
    """The same episodes in 1024 worlds (laid out in place) and in 2 (concatenated)."""
    large = ParticleSimulator(scenario, num_envs=1024, seed=3, n_agents=12, **options)
    small = ParticleSimulator(scenario, num_envs=2, seed=3, n_agents=12, **options)
    large.reset()
    for state in ("pos", "vel"):  # the first two of the large one's worlds
        getattr(small.world, state)[...] = getattr(large.world, state)[:2]
    small.world.state_changed()
    assert large.observe().observation.size >= observation_array.DIRECT_WRITE_MIN_SIZE
    rng = np.random.default_rng(0)
    for _ in range(5):
        action = rng.uniform(-1, 1, (1024, 12, large.action_dim))
        large.step(action)
        small.step(action[:2])
        np.testing.assert_array_equal(large.observe().observation[:2], small.observe().observation)
