"""A full observation laid out the same way at every size."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_safe_marl.envs import ParticleSimulator
from torchrl_safe_marl.envs.scenarios import observation_layout
from torchrl_safe_marl.envs.scenarios.base import other_agents
from torchrl_safe_marl.envs.scenarios.observation_layout import ObservationLayout
from torchrl_safe_marl.envs.world import EntitySpec, World


def _world(num_envs: int, n_agents: int, n_marks: int, dim_p: int) -> World:
    n_entities = n_agents + n_marks
    spec = EntitySpec.build([0.1] * n_entities, [True] * n_entities, [True] * n_entities)
    world = World(num_envs=num_envs, n_agents=n_agents, entities=spec, dim_p=dim_p)
    rng = np.random.default_rng(dim_p)
    world.pos[...] = rng.normal(size=world.pos.shape)
    world.vel[...] = rng.normal(size=world.vel.shape)
    return world


@pytest.mark.parametrize("dim_p", [2, 3])
def test_both_layouts_give_the_definition_to_the_bit(
    dim_p: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    num_envs, n_agents, n_marks = 7, 5, 4
    world = _world(num_envs, n_agents, n_marks, dim_p)
    agents, marks = np.arange(n_agents)[:, None], np.arange(n_agents, n_agents + n_marks)
    layout = ObservationLayout(n_agents, n_agents + n_marks, dim_p)
    layout.velocities(agents).positions(marks, relative=True)
    layout.positions(other_agents(n_agents), relative=True).zeros(2).positions(marks)
    results = {}
    for name, threshold in (("gathered", 10**9), ("in_place", 0)):
        monkeypatch.setattr(observation_layout, "IN_PLACE_MIN_SIZE", threshold)
        results[name] = layout.evaluate(world)
    pos, vel = world.pos, world.vel
    expected = np.concatenate(
        [
            vel[:, :n_agents],
            (pos[:, None, marks] - pos[:, :n_agents, None]).reshape(num_envs, n_agents, -1),
            np.stack(
                [pos[:, other_agents(n_agents)[i]] - pos[:, i : i + 1] for i in range(n_agents)],
                axis=1,
            ).reshape(num_envs, n_agents, -1),
            np.zeros((num_envs, n_agents, 2 * dim_p)),
            np.broadcast_to(pos[:, None, marks], (num_envs, n_agents, n_marks, dim_p)).reshape(
                num_envs, n_agents, -1
            ),
        ],
        axis=-1,
    ).astype(np.float32)
    for result in results.values():
        assert result.dtype == np.float32 and result.shape == (num_envs, n_agents, layout.size)
        np.testing.assert_array_equal(result, expected)


def test_a_block_of_the_wrong_shape_is_refused_naming_it() -> None:
    layout = ObservationLayout(n_agents=3, n_entities=5, dim_p=2)
    with pytest.raises(ValueError, match=r"\[N=3, k\] or \[k\], got \(2, 2\)"):
        layout.positions(np.zeros((2, 2), dtype=int))


@pytest.mark.parametrize(
    ("scenario", "options"),
    [("navigation", {}), ("obstacles", {}), ("navigation", {"num_agent_neighbors": 3})],
)
def test_a_large_world_observes_what_a_small_one_does(scenario: str, options: dict) -> None:
    """The same states in 1024 worlds (laid out in place) and in 2 (gathered)."""
    large = ParticleSimulator(scenario, num_envs=1024, seed=3, n_agents=12, **options)
    small = ParticleSimulator(scenario, num_envs=2, seed=3, n_agents=12, **options)
    large.reset()
    for state in ("pos", "vel"):  # the first two of the large one's worlds
        getattr(small.world, state)[...] = getattr(large.world, state)[:2]
    small.world.state_changed()
    assert large.observe().observation.size >= observation_layout.IN_PLACE_MIN_SIZE
    rng = np.random.default_rng(0)
    for _ in range(5):
        action = rng.uniform(-1, 1, (1024, 12, large.action_dim))
        large.step(action)
        small.step(action[:2])
        np.testing.assert_array_equal(large.observe().observation[:2], small.observe().observation)
