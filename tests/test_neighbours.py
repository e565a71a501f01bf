"""Neighbours from k-d trees against all pairs: the same sets, ties and cutoffs included."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_safe_marl.envs import EntitySpec, ParticleEnv, World
from torchrl_safe_marl.envs.neighbours import k_nearest, pairs_within, trees, use_tree
from torchrl_safe_marl.envs.scenarios.constraints import collision_constraints, overlap_counts
from torchrl_safe_marl.envs.scenarios.local_observation import pairwise_distances


def _lattice(num_envs: int, side: int, dim_p: int = 2, spacing: float = 0.1) -> np.ndarray:
    """Points on a square lattice: many exactly equal distances, ``[B, side^D, D]``."""
    axes = np.meshgrid(*[np.arange(side) * spacing] * dim_p, indexing="ij")
    points = np.stack([axis.ravel() for axis in axes], -1)
    return np.broadcast_to(points, (num_envs, *points.shape)).copy()


def _all_pairs_nearest(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    distance = pairwise_distances(points, points)  # [B, N, N]
    n_points = points.shape[1]
    distance[:, np.arange(n_points), np.arange(n_points)] = np.inf
    index = np.argsort(distance, axis=-1, kind="stable")[..., :k]
    return index, np.take_along_axis(distance, index, -1)


@pytest.mark.parametrize("dim_p", [2, 3])
def test_tree_k_nearest_equals_a_stable_sort_of_all_pairs_with_ties(dim_p: int) -> None:
    points = _lattice(2, 6 if dim_p == 2 else 4, dim_p)  # every point has equal-distance neighbours
    points[1] += np.random.default_rng(0).normal(0, 1e-3, points[1].shape)  # one world without ties
    for k in (1, 4, 7, 13):
        index, distance = k_nearest(trees(points), points, k)
        expected_index, expected_distance = _all_pairs_nearest(points, k)
        np.testing.assert_array_equal(index, expected_index)
        np.testing.assert_array_equal(distance, expected_distance)


def test_tree_k_nearest_asks_for_more_when_the_first_candidates_cannot_be_sure() -> None:
    points = np.random.default_rng(1).uniform(0, 3, (1, 200, 2))
    points[0, :40] = points[0, 0]  # 40 coincident points: the first candidates are all ties
    index, _ = k_nearest(trees(points), points, 30)
    np.testing.assert_array_equal(index, _all_pairs_nearest(points, 30)[0])


def test_pairs_within_returns_every_pair_closer_than_the_cutoff_and_those_exactly_at_it() -> None:
    points = _lattice(1, 5)  # pairs at exactly 0.1, 0.1·√2, 0.2 …
    pairs = pairs_within(trees(points), 0.2)
    found = {(int(i), int(j)) for i, j in zip(pairs.first, pairs.second)}
    distance = pairwise_distances(points, points)[0]
    expected = {(i, j) for i in range(25) for j in range(i + 1, 25) if distance[i, j] <= 0.2}
    assert expected <= found  # the caller's own test decides the pairs at the cutoff
    assert all(distance[i, j] <= 0.2 + 1e-6 for i, j in found)


def _swarm_world(n_agents: int, num_envs: int, mode: str, seed: int = 0) -> World:
    spec = EntitySpec.build(
        [0.05] * n_agents + [0.1] * 3, [True] * n_agents + [False] * 3, [True] * (n_agents + 3)
    )
    world = World(
        num_envs=num_envs, n_agents=n_agents, entities=spec, dt=0.03, damping=0.1,
        neighbour_search=mode,
    )  # fmt: skip
    rng = np.random.default_rng(seed)
    world.pos[:] = rng.uniform(0, np.sqrt(n_agents / 8.0), world.pos.shape)
    world.vel[:] = rng.uniform(-0.5, 0.5, world.vel.shape)
    return world


def test_overlap_counts_from_trees_equal_all_pairs_with_agents_exactly_touching() -> None:
    counts = {}
    for mode in ("all_pairs", "tree"):
        world = _swarm_world(150, 2, mode)
        world.pos[0, 1] = world.pos[0, 0] + [0.1, 0.0]  # touching: not overlapping (<)
        world.pos[0, 2] = world.pos[0, 0] + [0.0, 0.0999]  # overlapping
        counts[mode] = overlap_counts(world, slice(0, 150))
    np.testing.assert_array_equal(counts["tree"], counts["all_pairs"])
    assert counts["tree"].sum() > 2  # the dense world has overlaps of its own


def test_contact_forces_from_trees_equal_all_pairs_to_float_rounding() -> None:
    forces = {mode: _swarm_world(200, 2, mode).contact_forces() for mode in ("all_pairs", "tree")}
    assert np.abs(forces["all_pairs"]).max() > 1.0
    np.testing.assert_allclose(forces["tree"], forces["all_pairs"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("restricted", [False, True])
def test_collision_constraints_from_trees_equal_all_pairs(restricted: bool) -> None:
    n_agents = 130
    allowed = np.random.default_rng(2).random((n_agents, n_agents)) < (0.05 if restricted else 1)
    results = {}
    for mode in ("all_pairs", "tree"):
        world = _swarm_world(n_agents, 2, mode, seed=3)
        world.pos[0, 1] = world.pos[0, 0] + [0.3, 0.0]  # a tie: agents 1 and 2 equally far
        world.pos[0, 2] = world.pos[0, 0] - [0.3, 0.0]
        world.vel[0, :3] = 0.0
        results[mode] = collision_constraints(
            world, 2.0, 6, obstacle_idx=np.arange(n_agents, n_agents + 3),
            n_constraint_obstacles=2, margin=0.02, agent_pairs=allowed if restricted else None,
        )  # fmt: skip
    tree, dense = results["tree"], results["all_pairs"]
    np.testing.assert_array_equal(tree.value, dense.value)
    np.testing.assert_array_equal(tree.jacobian, dense.jacobian)
    np.testing.assert_array_equal(tree.partner, dense.partner)
    if restricted:  # some agents have fewer allowed partners than slots
        assert (dense.partner[..., :6] == -1).any()


def test_a_swarm_rollout_is_the_same_with_trees_and_with_all_pairs() -> None:
    rollouts = []
    for mode in ("all_pairs", "tree"):
        env = ParticleEnv("swarm", num_envs=2, n_agents=120, density=8.0, seed=1, max_steps=30)
        env.simulator.world.neighbour_search = mode
        torch.manual_seed(0)
        rollouts.append(env.rollout(30, break_when_any_done=False))
    dense, tree = rollouts
    assert dense["next", "agents", "info", "collisions"].sum() > 0  # a crowd that collides
    for key in ("observation", "reward", "constraint", "constraint_jacobian", "constraint_partner"):
        torch.testing.assert_close(tree["next", "agents", key], dense["next", "agents", key])
    torch.testing.assert_close(tree["next", "agents", "info"], dense["next", "agents", "info"])


def test_auto_mode_uses_trees_for_many_points_only() -> None:
    assert not use_tree(8) and use_tree(1024)
    assert use_tree(8, "tree") and not use_tree(1024, "all_pairs")
    with pytest.raises(ValueError, match="neighbour_search must be one of"):
        use_tree(8, "grid")
