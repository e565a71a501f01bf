"""Physics of the batched particle world."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from torchrl_safe_marl.envs import EntitySpec, World

bounded_forces = arrays(np.float64, (4, 3, 2), elements=st.floats(-5.0, 5.0))


def _world(max_speed: float | None = None, num_envs: int = 4) -> World:
    spec = EntitySpec.build(
        sizes=[0.15, 0.15, 0.15, 0.2],
        movable=[True, True, True, False],
        collide=[True, True, True, True],
        max_speed=[max_speed] * 3 + [None],
    )
    world = World(num_envs=num_envs, n_agents=3, entities=spec)
    world.pos[:] = np.random.default_rng(0).uniform(-0.5, 0.5, world.pos.shape)
    return world


@settings(max_examples=30, deadline=None)
@given(forces=arrays(np.float64, (25, 4, 3, 2), elements=st.floats(-5.0, 5.0)))
def test_no_nan_under_any_bounded_force(forces: np.ndarray) -> None:
    world = _world()
    world.pos[:, 1] = world.pos[:, 0]  # coincident entities too
    for force in forces:
        world.step(force)
    assert np.isfinite(world.pos).all() and np.isfinite(world.vel).all()


@settings(max_examples=30, deadline=None)
@given(force=bounded_forces)
def test_speed_never_exceeds_max_speed(force: np.ndarray) -> None:
    world = _world(max_speed=0.7)
    for _ in range(10):
        world.step(force)
        speed = np.linalg.norm(world.agent_vel, axis=-1)
        assert speed.max() <= 0.7 + 1e-12


def test_contact_forces_are_equal_and_opposite() -> None:
    spec = EntitySpec.build([0.15] * 4, [True] * 4, [True] * 4)
    world = World(num_envs=8, n_agents=4, entities=spec)
    world.pos[:] = np.random.default_rng(1).uniform(-0.3, 0.3, world.pos.shape)
    forces = world.contact_forces()  # [B, 4, 2]
    assert np.abs(forces.sum(axis=1)).max() < 1e-9  # Newton's third law, summed over pairs
    assert np.abs(forces).max() > 1.0  # the entities do overlap


def test_static_entities_never_move() -> None:
    world = _world()
    obstacle = world.pos[:, 3].copy()
    for _ in range(20):
        world.step(np.ones((4, 3, 2)) * 5.0)
    np.testing.assert_array_equal(world.pos[:, 3], obstacle)


def test_integration_order_is_position_then_velocity() -> None:
    """mpe2 core.World.integrate_state: p uses the old velocity, then v is updated."""
    spec = EntitySpec.build([0.05], [True], [False])
    world = World(num_envs=1, n_agents=1, entities=spec)
    world.vel[0, 0] = (1.0, 0.0)
    world.step(np.array([[[5.0, 0.0]]]))
    np.testing.assert_allclose(world.pos[0, 0], (0.1, 0.0))
    np.testing.assert_allclose(world.vel[0, 0], (1.0 * 0.75 + 5.0 * 0.1, 0.0))


def test_worlds_of_a_batch_are_independent() -> None:
    world = _world(num_envs=4)
    single = _world(num_envs=4)
    force = np.random.default_rng(2).uniform(-5, 5, (4, 3, 2))
    for _ in range(10):
        world.step(force)
        single.step(np.concatenate([force[:1], np.zeros((3, 3, 2))]))
    np.testing.assert_allclose(world.pos[0], single.pos[0])


def test_contact_forces_follow_mpe2_pairwise_formula() -> None:
    """mpe2 get_collision_force for every movable collider, summed over its partners."""
    # agents 0-2 (agent 1 does not collide), a landmark, two obstacles; 3-D
    spec = EntitySpec.build(
        [0.15, 0.1, 0.2, 0.05, 0.3, 0.25],
        movable=[True, True, True, False, False, False],
        collide=[True, False, True, False, True, True],
    )
    world = World(num_envs=5, n_agents=3, entities=spec, dim_p=3)
    world.pos[:] = np.random.default_rng(3).uniform(-0.4, 0.4, world.pos.shape)
    expected = np.zeros((5, 3, 3))
    k, size = world.contact_margin, spec.size
    for a in (0, 2):
        for b in (0, 2, 4, 5):
            if a == b:
                continue
            delta = world.pos[:, a] - world.pos[:, b]  # [B, D]
            dist = np.linalg.norm(delta, axis=-1, keepdims=True)
            penetration = np.logaddexp(0, -(dist - size[a] - size[b]) / k) * k
            expected[:, a] += world.contact_force * delta / dist * penetration
    np.testing.assert_allclose(world.contact_forces(), expected, rtol=1e-12, atol=1e-12)
    assert np.abs(expected).max() > 1.0  # the entities do overlap
