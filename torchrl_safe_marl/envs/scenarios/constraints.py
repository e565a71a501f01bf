"""Distance-based safety constraints shared by the scenarios.

The constraints are written on each agent's *coasting path*: the segment from its
next position ``p⁺ = p + v·dt`` (already fixed: mpe2 moves a particle with its old
velocity before the force acts) to its *stopping point* ``q = p + v·dt/d``, where it
would come to rest under zero control (``d`` the damping). Under zero control every
later position lies on that segment. One step later the path runs from
``p⁺⁺ = p⁺ + v′·dt`` to ``q′``, with

    v′ = (1 − d)·v + F·dt/m,   p⁺⁺ = p⁺ + (1 − d)·v·dt + F·dt²/m,   q′ = q + F·dt²/(m·d),

both ends linear in the control force ``F`` (exactly so away from contacts and the
speed limit). A pair constraint is ``c = r_i + r_j + margin − min_{x ∈ S_ij} ‖x‖``
over the pair's relative path ``S_ij = [p⁺_i − p⁺_j, q_i − q_j]`` (both agents coast
with the same damping, so it is a segment too), ``τ`` the fraction of the way to its
closest point ``x(τ)``. During the step the pair covers the first fraction ``d`` of
the path, so at ``s'`` the closest point is ``x(σ)``, ``σ = max(τ, d)``, and it moves
with ``σ`` of the stopping points' displacement:

    ∂c(s')/∂a_i = −(dt²/(m_i·d)) · σ · u_ijᵀ · ∂F_i/∂a_i,   u_ij = x(σ)/‖x(σ)‖,

and the partner's jacobian is the negated row. A pair at rest has a one-point path
and takes ``σ = 1``, the side on which a move towards the partner is predicted
exactly (a move away changes ``c`` by ``d`` times as much). Obstacles are static (their path
is a point); the boundary is a half-space, for which the stopping point is enough:
``±q_d + r − L ≤ 0``.

Why the path and not the stopping point alone: an agent that slides past an obstacle
has its stopping point beyond it while its next position is inside it, so a
constraint on ``q`` holds through the collision. With the path, ``c ≤ 0`` means the
next position is collision-free, and zero control keeps ``c(s') ≤ c(s)`` (the next
path is a piece of the current one), so the linearized constraints stay satisfiable.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from torchrl_safe_marl.envs.neighbours import (
    Candidates,
    nearest_by,
    pairs_within,
    tree_candidates,
    trees,
    use_tree,
)
from torchrl_safe_marl.envs.scenarios.base import Constraints
from torchrl_safe_marl.envs.world import World, as_slice, squared_norm

_EPS = 1e-9
ABSENT_VALUE = -1.0  # value of a slot with no allowed partner: inactive, zero jacobian
AGENT_CANDIDATES = 10  # nearest agents by position a tree search starts from


def neighbour_count(name: str, requested: int | None, available: int) -> int:
    """How many nearest neighbours of one kind an agent is constrained against.

    Args:
        name: the scenario parameter, for the error message (``"n_constraint_agents"``).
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
    """Where each entity would coast to rest with no force, ``[B, E, D]`` (memoised)."""
    return world.memo("stopping_points", lambda: world.pos + world.vel * (world.dt / world.damping))


def next_positions(world: World) -> np.ndarray:
    """Where each entity is after the next step, whatever the force, ``[B, E, D]`` (memoised)."""
    return world.memo("next_positions", lambda: world.pos + world.vel * world.dt)


@functools.cache
def _wall_normals(dim_p: int) -> np.ndarray:
    """Outward normals of the walls ``+x, −x, +y, −y, …``, ``[2·D, D]``."""
    eye = np.eye(dim_p)
    walls = np.stack([sign * eye[d] for d in range(dim_p) for sign in (1.0, -1.0)])
    walls.flags.writeable = False
    return walls


def collision_constraints(
    world: World,
    force_jacobian: np.ndarray | float | None,
    n_constraint_agents: int,
    obstacle_idx: np.ndarray | None = None,
    n_constraint_obstacles: int = 0,
    margin: float = 0.0,
    boundary: float | Sequence[float] | None = None,
    agent_pairs: np.ndarray | None = None,
) -> Constraints:
    """Collision (and boundary) constraints of every agent, nearest first.

    Args:
        world: the batched world; agents are entities ``0 .. N-1``.
        force_jacobian: ``∂F/∂a`` ``[B, N, D, A]``; or, for a force ``F = g·a``, its
            gain ``g`` (a scalar or ``[N]``, :meth:`.Scenario.force_gain`), which gives
            the same jacobian without the matrix product; or ``None`` (no analytic
            jacobian).
        n_constraint_agents: number of nearest other agents constrained against.
        obstacle_idx: entity indices of the obstacles, ``[M]``.
        n_constraint_obstacles: number of nearest obstacles constrained against.
        margin: extra clearance added to the sum of radii.
        boundary: half-width ``L`` of the arena (one for every axis, or one per
            axis), adds ``2·D`` wall constraints.
        agent_pairs: ``[N, N]`` bool, which other agents each agent may be
            constrained against (default: all). Slots left without an allowed
            partner hold :data:`ABSENT_VALUE` with a zero jacobian and partner ``-1``.

    Returns:
        :class:`Constraints` with ``K = n_constraint_agents + n_constraint_obstacles
        (+ 2·D)`` columns, ordered: agents (nearest first), obstacles (nearest
        first), walls (``+x, −x, +y, −y, …``).
    """
    n_agents = world.n_agents
    obstacle_idx = np.zeros(0, dtype=int) if obstacle_idx is None else np.asarray(obstacle_idx)
    neighbour_count("n_constraint_agents", n_constraint_agents, n_agents - 1)
    neighbour_count("n_constraint_obstacles", n_constraint_obstacles, len(obstacle_idx))
    # Computed batch-last, [N, …, B], the layout of the world's state: numpy's loops then
    # run along the batch. The results are [B, N, …] views.
    paths = _Paths(
        world,
        q=stopping_points(world).transpose(1, 2, 0),  # [E, D, B]
        p_next=next_positions(world).transpose(1, 2, 0),  # [E, D, B]
        margin=margin,
    )
    allowed = ~np.eye(n_agents, dtype=bool)  # [N, N]
    if agent_pairs is not None:
        allowed &= np.asarray(agent_pairs, dtype=bool)
    blocks: list[_Block] = []
    if n_constraint_agents > 0:
        blocks.append(_pair_block(paths, np.arange(n_agents), n_constraint_agents, allowed))
    if n_constraint_obstacles > 0:
        blocks.append(_pair_block(paths, obstacle_idx, n_constraint_obstacles, None))
    if boundary is not None:
        blocks.append(_wall_block(paths, boundary))
    return _assembled(world, blocks, *_stopping_point_gains(world, force_jacobian))


class _Paths(NamedTuple):
    """The entities' coasting paths, batch-last, and the clearance margin."""

    world: World
    q: np.ndarray  # [E, D, B] stopping points
    p_next: np.ndarray  # [E, D, B] next positions
    margin: float


class _Nearest(NamedTuple):
    """Each agent's nearest partners and their pairs' relative paths, ``[N, k, B]``."""

    partner: np.ndarray  # entity indices
    clearance: np.ndarray  # r_i + r_o + margin
    dist: np.ndarray  # ‖x(τ)‖
    along: np.ndarray  # τ
    length: np.ndarray  # ‖v‖²
    start: list[np.ndarray]  # r⁺ = p⁺_i − p⁺_o, per coordinate
    path: list[np.ndarray]  # v = r_q − r⁺, per coordinate


# a block of k constraints: values and partners [N, k, B], ∂c/∂q_i [N, k, D, B]
_Block = tuple[np.ndarray, np.ndarray, np.ndarray]


def _stopping_point_gains(
    world: World, force_jacobian: np.ndarray | float | None
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``∂q'/∂a = dt²/(m·d) · ∂F/∂a`` ``[B, N, D, A]``, or for ``F = g·a`` the factor
    ``g_q`` ``[N]``, as ``(dq_da, dq_gain)`` (the other ``None``; both without a jacobian)."""
    gain = world.dt**2 / (world.entities.mass[: world.n_agents] * world.damping)  # [N]
    if force_jacobian is not None and np.ndim(force_jacobian) <= 1:
        return None, gain * force_jacobian  # [N]
    if force_jacobian is not None:
        return gain[None, :, None, None] * force_jacobian, None
    return None, None


def _pair_block(
    paths: _Paths, others: np.ndarray, count: int, allowed: np.ndarray | None
) -> _Block:
    """Each agent's constraints against its ``count`` nearest of ``others`` by coasting
    path (``allowed`` ``[N, N]``: which agents it may pair with; ``None`` for obstacles)."""
    world = paths.world
    n_agents = world.n_agents
    if allowed is not None and use_tree(n_agents, world.neighbour_search):
        near = _nearest_from_trees(paths, count, allowed)
    else:
        near = _nearest_of_all(paths, others, count, allowed)
    value = near.clearance - near.dist
    # During the step the pair covers the first fraction d of its path, so at s′ the
    # closest point is the one at σ = max(τ, d), and it moves with σ of the stopping
    # point's displacement: ∂c(s′)/∂q′_i = −σ · x(σ)/‖x(σ)‖. A pair at rest has a
    # one-point path, whose distance moves with the stopping point's when the pair
    # approaches (σ = 1: the side of the kink that a move towards the partner is on).
    sigma = np.where(near.length > 0, np.maximum(near.along, world.damping), 1.0)
    moved = [r + sigma * v for r, v in zip(near.start, near.path)]
    scale = sigma / np.maximum(np.sqrt(squared_norm(moved)), _EPS)
    direction = np.stack([-scale * x for x in moved], axis=2)
    partner = near.partner
    if allowed is None:
        return value, direction, np.full(partner.shape, -1)
    if allowed.sum(axis=1).min() >= count:  # every slot has an allowed partner
        return value, direction, partner
    absent = ~allowed[np.arange(n_agents)[:, None, None], partner]
    return (
        np.where(absent, ABSENT_VALUE, value),
        np.where(absent[:, :, None], 0.0, direction),
        np.where(absent, -1, partner),
    )


def _nearest_from_trees(paths: _Paths, count: int, allowed: np.ndarray) -> _Nearest:
    """The nearest allowed agents from k-d trees, their pair quantities computed alone."""
    world = paths.world
    n_agents, q, p_next = world.n_agents, paths.q, paths.p_next
    radius = world.entities.size
    partner = nearest_path_partners(world, count, allowed)  # [N, count, B]
    envs = np.arange(world.num_envs)
    start = [p_next[:n_agents, None, d] - p_next[partner, d, envs] for d in range(world.dim_p)]
    path = [q[:n_agents, None, d] - q[partner, d, envs] - r for d, r in enumerate(start)]
    along, length, dist = _closest_on_paths(start, path)
    clearance = radius[:n_agents, None, None] + radius[partner] + paths.margin
    return _Nearest(partner, clearance, dist, along, length, start, path)


def _nearest_of_all(
    paths: _Paths, others: np.ndarray, count: int, allowed: np.ndarray | None
) -> _Nearest:
    """The nearest of ``others`` from every pair's relative coasting path, from
    ``r⁺ = p⁺_i − p⁺_o`` to ``r_q = q_i − q_o``, ``[N, M, B]``."""
    world = paths.world
    n_agents, num_envs, q, p_next = world.n_agents, world.num_envs, paths.q, paths.p_next
    radius = world.entities.size
    p_others, q_others = p_next[as_slice(others)], q[as_slice(others)]  # [M, D, B]
    start = [p_next[:n_agents, None, d] - p_others[None, :, d] for d in range(world.dim_p)]
    path = [q[:n_agents, None, d] - q_others[None, :, d] - r for d, r in enumerate(start)]
    along, length, dist = _closest_on_paths(start, path)
    if allowed is not None:
        dist[~allowed] = np.inf  # no self-pairs, no excluded pairs
    nearest = np.argsort(dist, axis=1, kind="stable")[:, :count]  # [N, count, B]
    # the nearest partners' entries, gathered by a flat take of (i·M + m)·B + b from [N, M, B]
    flat = (np.arange(n_agents)[:, None, None] * dist.shape[1] + nearest) * num_envs
    flat += np.arange(num_envs)
    return _Nearest(
        partner=np.take(others, nearest),
        clearance=radius[:n_agents, None, None] + np.take(radius[others], nearest) + paths.margin,
        dist=np.take(dist, flat),  # [N, count, B]
        along=np.take(along, flat),
        length=np.take(length, flat),
        start=[np.take(r, flat) for r in start],
        path=[np.take(v, flat) for v in path],
    )


def _wall_block(paths: _Paths, boundary: float | Sequence[float]) -> _Block:
    """The ``2·D`` wall constraints ``±q_d + r − L`` of each agent (walls ``+x, −x, …``)."""
    world = paths.world
    n_agents, num_envs, dim_p = world.n_agents, world.num_envs, world.dim_p
    q_agents = paths.q[:n_agents]  # [N, D, B]
    walls = _wall_normals(dim_p)  # [2·D, D]
    half_width = np.repeat(np.broadcast_to(np.asarray(boundary, float), (dim_p,)), 2)
    signed = np.empty((n_agents, 2 * dim_p, num_envs))  # walls · q_i: +q_x, −q_x, …
    signed[:, 0::2] = q_agents
    signed[:, 1::2] = -q_agents
    return (
        signed + world.entities.size[:n_agents, None, None] - half_width[:, None],
        np.broadcast_to(walls[..., None], (n_agents, *walls.shape, num_envs)),
        np.full(signed.shape, -1),
    )


def _assembled(
    world: World, blocks: list[_Block], dq_da: np.ndarray | None, dq_gain: np.ndarray | None
) -> Constraints:
    """The blocks side by side as :class:`Constraints` ``[B, N, K]``, their jacobians
    ``∂c/∂a = ∂c/∂q_i · ∂q'/∂a`` (``None`` without ``dq_da`` or ``dq_gain``)."""
    n_agents, num_envs = world.n_agents, world.num_envs
    if not blocks:
        empty = np.zeros((num_envs, n_agents, 0))
        n_actions = (
            world.dim_p if dq_gain is not None else None if dq_da is None else dq_da.shape[-1]
        )
        jac = None if n_actions is None else np.zeros((num_envs, n_agents, 0, n_actions))
        return Constraints(empty, jac, empty.astype(np.int64))
    values, directions, partners = (list(parts) for parts in zip(*blocks))
    value = _joined(values).transpose(2, 0, 1)  # [B, N, K]
    direction = _joined(directions)  # [N, K, D, B]
    if dq_gain is not None:  # ∂c/∂a = ∂c/∂q_i · g_q, [B, N, K, D = A]
        jacobian = (direction * dq_gain[:, None, None, None]).transpose(3, 0, 1, 2)
    elif dq_da is not None:
        jacobian = np.einsum("nkdb,bnda->bnka", direction, dq_da)
    else:
        jacobian = None
    partner = _joined(partners).transpose(2, 0, 1).astype(np.int64)  # [B, N, K]
    return Constraints(value, jacobian, partner)


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    """Blocks ``[N, k, …]`` side by side along the constraints, ``[N, K, …]``."""
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)


def _closest_on_paths(
    start: list[np.ndarray], path: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``τ``, ``‖v‖²`` and ``‖x(τ)‖`` of the closest points of relative paths
    ``x(τ) = r⁺ + τ·v``, ``τ ∈ [0, 1]``, given per coordinate (``r⁺``: ``start``,
    ``v``: ``path``)."""
    dot = sum(r * v for r, v in zip(start, path))
    length = squared_norm(path)
    along = np.clip(-dot / np.maximum(length, _EPS**2), 0.0, 1.0)
    # ‖x(τ)‖² = ‖r⁺‖² + τ·(2·r⁺·v + τ·‖v‖²)
    dist = np.sqrt(np.maximum(squared_norm(start) + along * (2.0 * dot + along * length), 0.0))
    return along, length, dist


def nearest_path_partners(world: World, count: int, allowed: np.ndarray) -> np.ndarray:
    """The ``count`` allowed other agents nearest to each agent by coasting-path
    distance, found with k-d trees, ``[N, count, B]`` (nearest first, equal distances
    in agent order; a slot left without an allowed partner holds one that is not
    allowed, which :func:`collision_constraints` marks absent).

    Every point of an agent's coasting path lies within ``ℓ = ‖q − p‖`` of its
    position ``p``, so a pair's path distance is at least ``‖p_i − p_j‖ − ℓ_i − ℓ_j``:
    the agents nearest by position (:func:`agent_candidates`) hold the partners
    (:func:`.neighbours.nearest_by`).
    """
    n_agents, dim_p = world.n_agents, world.dim_p
    p_next = next_positions(world)[:, :n_agents]  # [B, N, D]
    q = stopping_points(world)[:, :n_agents]
    reach = np.linalg.norm(q - world.agent_pos, axis=-1)  # [B, N] ℓ
    reach = reach + reach.max(axis=1, keepdims=True)

    def path_distance(env: int, rows: np.ndarray, cand: np.ndarray) -> np.ndarray:
        start = [p_next[env, rows, None, d] - p_next[env, cand, d] for d in range(dim_p)]
        path = [q[env, rows, None, d] - q[env, cand, d] - r for d, r in enumerate(start)]
        dist = _closest_on_paths(start, path)[2]  # [r, C]
        dist[~allowed[rows[:, None], cand]] = np.inf
        return dist

    forest, first = agent_candidates(world)
    partner, _ = nearest_by(forest, world.agent_pos, count, path_distance, reach, first)
    return partner.transpose(1, 2, 0)


def agent_candidates(world: World) -> tuple[list, Candidates]:
    """Trees over the agents' positions and each agent's nearest agents by position
    (itself first), memoised for the state: what the constraints, the collisions and
    the observations of a step share (:mod:`.neighbours`)."""
    pos = world.agent_pos

    def compute() -> tuple[list, Candidates]:
        forest = trees(pos)
        return forest, tree_candidates(forest, pos, min(AGENT_CANDIDATES, world.n_agents))

    return world.memo("agent_candidates", compute)


def pair_collisions(world: World, rows: slice | np.ndarray, cols: slice | np.ndarray) -> np.ndarray:
    """Whether entity ``rows[i]`` overlaps ``cols[j]`` (mpe2 ``is_collision``), ``[B, R, C]``."""
    size = world.entities.size
    rows_idx = np.arange(world.n_entities)[rows]
    cols_idx = np.arange(world.n_entities)[cols]
    overlap = world.distances(rows_idx, cols_idx) < size[rows_idx, None] + size[None, cols_idx]
    return overlap & (rows_idx[:, None] != cols_idx[None, :])


def overlap_counts(world: World, others: slice | np.ndarray) -> np.ndarray:
    """Number of the entities ``others`` that each agent overlaps, ``[B, N]``.

    Among many agents (``others`` the agents, :attr:`.World.neighbour_search`) the
    pairs come from k-d trees; each is kept by the same test as :func:`pair_collisions`.
    """
    n_agents = world.n_agents
    agents_only = isinstance(others, slice) and range(world.n_entities)[others] == range(n_agents)
    if not (agents_only and use_tree(n_agents, world.neighbour_search)):
        return pair_collisions(world, slice(0, n_agents), others).sum(axis=-1)
    pos, size = world.agent_pos, world.entities.size[:n_agents]
    forest, _ = agent_candidates(world)
    pairs = pairs_within(forest, 2.0 * size.max())
    delta = [
        pos[pairs.world, pairs.first, d] - pos[pairs.world, pairs.second, d]
        for d in range(world.dim_p)
    ]
    overlap = np.sqrt(squared_norm(delta)) < size[pairs.first] + size[pairs.second]
    counts = np.bincount(
        np.concatenate(
            [pairs.world * n_agents + pairs.first, pairs.world * n_agents + pairs.second]
        ),
        np.tile(overlap, 2),
        world.num_envs * n_agents,
    )
    return counts.reshape(world.num_envs, n_agents).astype(np.int64)
