"""Distance-based safety constraints shared by the scenarios.

The constraints are written on each agent's *stopping point* ``q = p + v·dt/damping``,
where it would coast to rest under zero control. With mpe2's integration order
(position first, with the old velocity) the next position does not depend on the
action at all, so a constraint on ``p`` alone would give a safety layer nothing to
act on. The stopping point does: one step later

    q' = p + v·dt + ((1 − d)·v + F·dt/m)·dt/d = q + F·dt²/(m·d),

which is linear in the control force ``F`` (exactly so away from contacts and the
speed limit). Hence for a pair constraint ``c = r_i + r_j + margin − ‖q_i − q_j‖``

    ∂c(s')/∂a_i = −(dt²/(m_i·d)) · u_ijᵀ · ∂F_i/∂a_i,   u_ij = (q_i − q_j)/‖q_i − q_j‖,

and the partner's sensitivity is the negated row. The same holds for obstacles
(static, ``q = p``) and for the boundary ``±q_d + r − L ≤ 0``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import Constraints
from torchrl_safe_marl.envs.world import World

_EPS = 1e-9
ABSENT_VALUE = -1.0  # value of a slot with no allowed partner: inactive, zero sensitivity


def neighbour_count(name: str, requested: int | None, available: int) -> int:
    """How many nearest neighbours of one kind an agent is constrained against.

    Args:
        name: the scenario parameter, for the error message (``"n_agent_neighbors"``).
        requested: the count asked for, or ``None`` for the default ``min(2, available)``.
        available: how many neighbours of that kind an agent has.

    Raises:
        ValueError: if the count is outside ``[0, available]``.
    """
    count = min(2, available) if requested is None else int(requested)
    if not 0 <= count <= available:
        raise ValueError(f"{name}={count} must be in [0, {available}]")
    return count


def stopping_points(world: World) -> np.ndarray:
    """Where each entity would coast to rest with no force, ``[B, E, D]``."""
    return world.pos + world.vel * (world.dt / world.damping)


def collision_constraints(
    world: World,
    force_jacobian: np.ndarray | None,
    n_agent_neighbors: int,
    obstacle_idx: np.ndarray | None = None,
    n_obstacle_neighbors: int = 0,
    margin: float = 0.0,
    boundary: float | Sequence[float] | None = None,
    agent_pairs: np.ndarray | None = None,
) -> Constraints:
    """Collision (and boundary) constraints of every agent, nearest first.

    Args:
        world: the batched world; agents are entities ``0 .. N-1``.
        force_jacobian: ``∂F/∂a`` ``[B, N, D, A]`` or ``None`` (no analytic jacobian).
        n_agent_neighbors: number of nearest other agents constrained against.
        obstacle_idx: entity indices of the obstacles, ``[M]``.
        n_obstacle_neighbors: number of nearest obstacles constrained against.
        margin: extra clearance added to the sum of radii.
        boundary: half-width ``L`` of the arena (one for every axis, or one per
            axis), adds ``2·D`` wall constraints.
        agent_pairs: ``[N, N]`` bool, which other agents each agent may be
            constrained against (default: all). Slots left without an allowed
            partner hold :data:`ABSENT_VALUE` with a zero jacobian and partner ``-1``.

    Returns:
        :class:`Constraints` with ``K = n_agent_neighbors + n_obstacle_neighbors
        (+ 2·D)`` columns, ordered: agents (nearest first), obstacles (nearest
        first), walls (``+x, −x, +y, −y, …``).
    """
    n_agents, num_envs = world.n_agents, world.num_envs
    obstacle_idx = np.zeros(0, dtype=int) if obstacle_idx is None else np.asarray(obstacle_idx)
    if not 0 <= n_agent_neighbors <= n_agents - 1:
        raise ValueError(
            f"n_agent_neighbors={n_agent_neighbors} must be in [0, n_agents-1={n_agents - 1}]"
        )
    if not 0 <= n_obstacle_neighbors <= len(obstacle_idx):
        raise ValueError(
            f"n_obstacle_neighbors={n_obstacle_neighbors} must be in [0, {len(obstacle_idx)}]"
        )
    allowed = ~np.eye(n_agents, dtype=bool)  # [N, N]
    if agent_pairs is not None:
        allowed &= np.asarray(agent_pairs, dtype=bool)
    q = stopping_points(world)  # [B, E, D]
    q_agents = q[:, :n_agents]  # [B, N, D]
    radius = world.entities.size
    # ∂q'/∂a = dt²/(m·d) · ∂F/∂a, [B, N, D, A]
    dq_da = None
    if force_jacobian is not None:
        gain = world.dt**2 / (world.entities.mass[:n_agents] * world.damping)  # [N]
        dq_da = gain[None, :, None, None] * force_jacobian

    values, directions, partners = [], [], []

    def add_pairs(others: np.ndarray, count: int, is_agent: bool) -> None:
        if count == 0:
            return
        delta = q_agents[:, :, None, :] - q[:, None, others, :]  # [B, N, M, D]
        dist = np.sqrt(np.einsum("bnmd,bnmd->bnm", delta, delta))  # [B, N, M]
        if is_agent:
            dist = np.where(allowed, dist, np.inf)  # no self-pairs, no excluded pairs
        nearest = np.argsort(dist, axis=-1)[..., :count]  # [B, N, count]
        near_dist = np.take_along_axis(dist, nearest, axis=-1)
        near_delta = np.take_along_axis(delta, nearest[..., None], axis=2)  # [B, N, count, D]
        clearance = radius[:n_agents, None] + radius[others][nearest] + margin
        absent = np.isinf(near_dist)  # [B, N, count]
        values.append(np.where(absent, ABSENT_VALUE, clearance - near_dist))
        direction = -near_delta / np.maximum(near_dist, _EPS)[..., None]  # ∂c/∂q_i
        directions.append(np.where(absent[..., None], 0.0, direction))
        partner = others[nearest] if is_agent else np.full_like(nearest, -1)
        partners.append(np.where(absent, -1, partner))

    add_pairs(np.arange(n_agents), n_agent_neighbors, is_agent=True)
    add_pairs(obstacle_idx, n_obstacle_neighbors, is_agent=False)
    if boundary is not None:
        eye = np.eye(world.dim_p)
        walls = np.stack([sign * eye[d] for d in range(world.dim_p) for sign in (1.0, -1.0)])
        half_width = np.repeat(np.broadcast_to(np.asarray(boundary, float), (world.dim_p,)), 2)
        wall_values = (
            np.einsum("bnd,wd->bnw", q_agents, walls) + radius[:n_agents, None] - half_width
        )
        values.append(wall_values)
        directions.append(np.broadcast_to(walls, (num_envs, n_agents, *walls.shape)))
        partners.append(np.full(wall_values.shape, -1))

    if not values:
        empty = np.zeros((num_envs, n_agents, 0))
        jac = None if dq_da is None else np.zeros((num_envs, n_agents, 0, dq_da.shape[-1]))
        return Constraints(empty, jac, empty.astype(np.int64))
    value = np.concatenate(values, axis=-1)  # [B, N, K]
    direction = np.concatenate(directions, axis=2)  # [B, N, K, D]
    jacobian = None if dq_da is None else np.einsum("bnkd,bnda->bnka", direction, dq_da)
    return Constraints(value, jacobian, np.concatenate(partners, axis=-1).astype(np.int64))


def pair_collisions(world: World, rows: slice | np.ndarray, cols: slice | np.ndarray) -> np.ndarray:
    """Whether entity ``rows[i]`` overlaps ``cols[j]`` (mpe2 ``is_collision``), ``[B, R, C]``."""
    size = world.entities.size
    rows_idx = np.arange(world.n_entities)[rows]
    cols_idx = np.arange(world.n_entities)[cols]
    overlap = world.distances(rows_idx, cols_idx) < size[rows_idx, None] + size[None, cols_idx]
    return overlap & (rows_idx[:, None] != cols_idx[None, :])


def overlap_counts(world: World, others: slice | np.ndarray) -> np.ndarray:
    """Number of the entities ``others`` that each agent overlaps, ``[B, N]``."""
    return pair_collisions(world, slice(0, world.n_agents), others).sum(axis=-1)
