"""Batched multi-agent particle physics in numpy.

``World`` holds the state of ``num_envs`` independent particle worlds in one set of
arrays and advances all of them with array operations. The semantics are those of
mpe2's ``mpe2/_mpe_utils/core.py`` (itself OpenAI's multi-agent particle env):

* forces: the agents' control forces plus a soft contact force between every pair of
  colliding entities, ``f = contact_force * Δp/‖Δp‖ * k * softplus(-(‖Δp‖ - r_a - r_b)/k)``
  with ``k = contact_margin`` (``World.get_collision_force``);
* integration (``World.integrate_state``), in mpe2's order: position first, with the old
  velocity, then damping, then the force, then the speed limit::

      p ← p + v·dt ;  v ← v·(1 − damping) ;  v ← v + (f/m)·dt ;  v ← v·min(1, v_max/‖v‖)

Entities ``0 .. n_agents-1`` are the agents (movable unless marked static, as mpe2's
speaker); the others are landmarks and obstacles (static unless marked movable).
Each agent also has a communication state of ``dim_c`` values (mpe2's ``state.c``),
what it last said: set by :meth:`World.step` (mpe2 ``World.update_agent_state``),
zero for agents that do not speak.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from torchrl_safe_marl.envs.neighbours import NeighbourSearch, pairs_within, trees, use_tree

_MIN_DISTANCE = 1e-9  # guards Δp/‖Δp‖ for coincident entities (mpe2 would return NaN)
# Beyond a gap of CONTACT_REACH·k a pair's force k·softplus(−x/k) ≤ k·e^(−40) is below
# 2^−53 of the force of a touching pair (k·ln 2): less than the float64 rounding of any
# force in contact, so the pairs farther apart are left out of the sum.
CONTACT_REACH = 40.0


@dataclass
class EntitySpec:
    """Static properties of the entities of a world, one entry per entity.

    Args:
        size: radius of each entity, ``[E]``.
        movable: whether the entity is integrated, ``[E]``.
        collide: whether the entity takes part in contact forces, ``[E]``.
        mass: ``[E]``.
        max_speed: speed limit, ``inf`` for none, ``[E]``.
    """

    size: np.ndarray
    movable: np.ndarray
    collide: np.ndarray
    mass: np.ndarray
    max_speed: np.ndarray

    @classmethod
    def build(
        cls,
        sizes: list[float] | np.ndarray,
        movable: list[bool] | np.ndarray,
        collide: list[bool] | np.ndarray,
        mass: list[float] | np.ndarray | None = None,
        max_speed: list[float | None] | np.ndarray | None = None,
    ) -> EntitySpec:
        n_entities = len(sizes)
        mass = np.ones(n_entities) if mass is None else np.asarray(mass, dtype=np.float64)
        if max_speed is None:
            speed = np.full(n_entities, np.inf)
        else:
            speed = np.array([np.inf if s is None else s for s in max_speed], dtype=np.float64)
        return cls(
            size=np.asarray(sizes, dtype=np.float64),
            movable=np.asarray(movable, dtype=bool),
            collide=np.asarray(collide, dtype=bool),
            mass=mass,
            max_speed=speed,
        )


@dataclass
class World:
    """State and physics of ``num_envs`` particle worlds.

    Args:
        num_envs: number of independent worlds ``B``.
        n_agents: number of agents ``N`` (the first ``N`` entities).
        entities: static entity properties (``E`` entities).
        dim_p: position dimension ``D`` (2 or 3).
        dt: integration step (mpe2: 0.1).
        damping: velocity damping per step (mpe2: 0.25).
        contact_force: contact stiffness (mpe2: 1e2).
        contact_margin: softness of the contact (mpe2: 1e-3).
        dim_c: size of the communication state of each agent (mpe2: ``world.dim_c``).
        neighbour_search: how contacts, collisions, constraints and local observations
            find neighbours: ``"all_pairs"``, ``"tree"`` (k-d trees,
            :mod:`.neighbours`) or ``"auto"`` (trees from
            :data:`~.neighbours.TREE_MIN_POINTS` points a world on). The results are
            the same either way, to float rounding.

    ``pos`` and ``vel`` are ``[B, E, D]`` arrays laid out batch-last in memory (views
    of ``[E, D, B]`` storage), which makes numpy's loops long on small worlds.

    Examples:
        >>> import numpy as np
        >>> spec = EntitySpec.build([0.15, 0.15], [True, True], [True, True])
        >>> world = World(num_envs=4, n_agents=2, entities=spec)
        >>> world.step(np.ones((4, 2, 2)))
        >>> world.pos.shape
        (4, 2, 2)
    """

    num_envs: int
    n_agents: int
    entities: EntitySpec
    dim_p: int = 2
    dt: float = 0.1
    damping: float = 0.25
    contact_force: float = 1e2
    contact_margin: float = 1e-3
    dim_c: int = 0
    neighbour_search: NeighbourSearch = "auto"
    pos: np.ndarray = field(init=False)  # [B, E, D], batch-last in memory
    vel: np.ndarray = field(init=False)  # [B, E, D], batch-last in memory
    comm: np.ndarray = field(init=False)  # [B, N, dim_c] what each agent last said

    def __post_init__(self) -> None:
        n_entities = len(self.entities.size)
        use_tree(n_entities, self.neighbour_search)  # checks the mode
        if self.n_agents > n_entities:
            raise ValueError(f"n_agents={self.n_agents} exceeds the {n_entities} entities")
        # [B, E, D] views of batch-last storage [E, D, B]: numpy's elementwise loops then
        # run along the batch instead of along the 2 or 3 coordinates.
        self.pos = np.zeros((n_entities, self.dim_p, self.num_envs)).transpose(2, 0, 1)
        self.vel = np.zeros((n_entities, self.dim_p, self.num_envs)).transpose(2, 0, 1)
        self.comm = np.zeros((self.num_envs, self.n_agents, self.dim_c))
        self._movable_idx = np.flatnonzero(self.entities.movable)
        self._movable = as_slice(self._movable_idx)
        # The control forces act on the movable agents: rows of the movable entities.
        is_agent = self._movable_idx < self.n_agents
        self._agents_in_movable = as_slice(np.flatnonzero(is_agent))
        self._movable_agents = as_slice(self._movable_idx[is_agent])
        movable = self._movable_idx
        self._mass = self.entities.mass[movable, None]  # [M, 1]
        self._max_speed = self.entities.max_speed[movable]  # [M]
        self._speed_limited = bool(np.isfinite(self._max_speed).any())
        # Contact forces act between colliding entities only: on the movable colliders
        # (rows) from every collider (columns), no self-contact.
        colliders = np.flatnonzero(self.entities.collide)
        self._contact_rows = np.intersect1d(self._movable_idx, colliders)
        self._contact_cols = colliders
        self._rows, self._cols = as_slice(self._contact_rows), as_slice(colliders)
        self._contact_rows_in_movable = np.searchsorted(self._movable_idx, self._contact_rows)
        self._rows_are_movable = len(self._contact_rows) == len(movable)
        # Pair quantities in the layout [C, R] (columns first) of the contact sums.
        self._not_self = (self._contact_rows[None, :] != colliders[:, None]).astype(np.float64)
        size = self.entities.size
        self._pair_radius = size[None, self._contact_rows] + size[colliders, None]  # [C, R]
        self._memo: dict[str, np.ndarray] = {}

    def memo(self, key: str, compute: Callable[[], np.ndarray]) -> np.ndarray:
        """Value of ``compute()`` for the current state, computed once per state.

        Observation, reward, constraints and metrics of a step share quantities such
        as pairwise distances; this computes each once. Any change of state must go
        through :meth:`step` or be followed by :meth:`state_changed`.
        """
        if key not in self._memo:
            self._memo[key] = compute()
        return self._memo[key]

    def state_changed(self) -> None:
        """Forget the values memoised for the previous state."""
        self._memo.clear()

    @property
    def n_entities(self) -> int:
        return self.pos.shape[1]

    @property
    def agent_pos(self) -> np.ndarray:
        """Agent positions, ``[B, N, D]`` (a view)."""
        return self.pos[:, : self.n_agents]

    @property
    def agent_vel(self) -> np.ndarray:
        """Agent velocities, ``[B, N, D]`` (a view)."""
        return self.vel[:, : self.n_agents]

    def contact_forces(self) -> np.ndarray:
        """Soft contact force on every movable entity from all others, ``[B, M, D]``.

        Follows ``World.get_collision_force`` in mpe2: the force on ``a`` from ``b`` is
        ``contact_force · (p_a − p_b)/‖p_a − p_b‖ · k·log(1 + exp(−(‖p_a − p_b‖ − r_a − r_b)/k))``.
        Many colliders (:attr:`neighbour_search`) sum only the pairs within
        ``r_a + r_b + CONTACT_REACH·k``: the others' force is below the float64
        rounding of a touching pair's.
        """
        num_envs, dim_p = self.num_envs, self.dim_p
        if len(self._contact_rows) == 0 or len(self._contact_cols) < 2:
            return np.zeros((num_envs, len(self._movable_idx), dim_p))
        if use_tree(len(self._contact_cols), self.neighbour_search):
            return self._near_contact_forces()
        p_rows, p_cols = self.pos[:, self._rows], self.pos[:, self._cols]  # [B, R, D], [B, C, D]
        # p_a − p_b one coordinate at a time, D × [B, C, R]: numpy then sums over the
        # partners b (axis 1) in their order, as mpe2 (and the einsum this replaced) did.
        delta = [p_rows[:, None, :, d] - p_cols[:, :, None, d] for d in range(dim_p)]
        dist = np.sqrt(squared_norm(delta))  # [B, C, R]
        k = self.contact_margin
        penetration = np.logaddexp(0.0, -(dist - self._pair_radius) / k) * k
        magnitude = self.contact_force * penetration / np.maximum(dist, _MIN_DISTANCE)
        magnitude *= self._not_self
        contact = np.stack([(magnitude * offset).sum(axis=1) for offset in delta], -1)  # [B, R, D]
        if self._rows_are_movable:
            return contact
        force = np.zeros((num_envs, len(self._movable_idx), dim_p))
        force[:, self._contact_rows_in_movable] = contact
        return force

    def _near_contact_forces(self) -> np.ndarray:
        """:meth:`contact_forces` from the pairs a k-d tree finds within reach (the
        same forces, summed in another order)."""
        num_envs, dim_p, k = self.num_envs, self.dim_p, self.contact_margin
        cols, n_rows = self._contact_cols, len(self._contact_rows)
        p_cols = self.pos[:, cols]  # [B, C, D]
        sizes = self.entities.size[cols]
        pairs = pairs_within(trees(p_cols), 2.0 * sizes.max() + CONTACT_REACH * k).both_ways()
        row_of_col = np.full(len(cols), -1)  # collider → its row among the movable ones
        row_of_col[np.searchsorted(cols, self._contact_rows)] = np.arange(n_rows)
        rows = row_of_col[pairs.first]
        keep = rows >= 0
        world, rows = pairs.world[keep], rows[keep]
        first, second = (
            world * len(cols) + pairs.first[keep],
            world * len(cols) + pairs.second[keep],
        )
        flat_pos = p_cols.reshape(-1, dim_p)
        delta = [flat_pos[first, d] - flat_pos[second, d] for d in range(dim_p)]  # D × [P]
        dist = np.sqrt(squared_norm(delta))
        radius = sizes[pairs.first[keep]] + sizes[pairs.second[keep]]
        penetration = np.logaddexp(0.0, -(dist - radius) / k) * k
        magnitude = self.contact_force * penetration / np.maximum(dist, _MIN_DISTANCE)
        target = world * n_rows + rows
        size = num_envs * n_rows
        contact = np.stack(
            [np.bincount(target, magnitude * offset, size).astype(np.float64) for offset in delta],
            -1,
        ).reshape(num_envs, n_rows, dim_p)
        if self._rows_are_movable:
            return contact
        force = np.zeros((num_envs, len(self._movable_idx), dim_p))
        force[:, self._contact_rows_in_movable] = contact
        return force

    def step(self, agent_force: np.ndarray, communication: np.ndarray | None = None) -> None:
        """Advance every world by ``dt`` under the agents' control forces ``[B, N, D]``.

        ``communication`` ``[B, N, dim_c]``, what each agent says this step (zero for the
        silent ones), becomes the communication state, as mpe2 copies ``action.c``
        into ``state.c``; ``None`` leaves it unchanged.
        """
        self.state_changed()
        if communication is not None:
            self.comm[...] = communication
        force = self.contact_forces()  # [B, M, D], a new array
        force[:, self._agents_in_movable] += np.asarray(agent_force)[:, self._movable_agents]
        movable = self._movable
        # mpe2 core.World.integrate_state: position with the old velocity, then velocity.
        self.pos[:, movable] += self.vel[:, movable] * self.dt
        vel = self.vel[:, movable] * (1.0 - self.damping)
        vel += force / self._mass * self.dt
        if self._speed_limited:
            speed = np.sqrt(
                squared_norm([vel[..., d] for d in range(self.dim_p)], like_einsum=False)
            )
            max_speed = self._max_speed  # [M]
            scale = np.where(speed > max_speed, max_speed / np.maximum(speed, _MIN_DISTANCE), 1.0)
            vel *= scale[..., None]
        self.vel[:, movable] = vel

    def distances(self, rows: slice | np.ndarray, cols: slice | np.ndarray) -> np.ndarray:
        """Euclidean distances between entity sets, ``[B, |rows|, |cols|]``."""
        p_rows, p_cols = self.pos[:, rows], self.pos[:, cols]
        delta = [p_rows[:, :, None, d] - p_cols[:, None, :, d] for d in range(self.dim_p)]
        return np.sqrt(squared_norm(delta))


def squared_norm(components: list[np.ndarray], like_einsum: bool = True) -> np.ndarray:
    """``Σ_d x_d²`` of vectors given one coordinate array ``x_d`` each (a new array).

    Adds the squares in the order of the reductions it replaced, so that results stay
    the same to the last bit: numpy's ``einsum`` over a last axis of three
    (``like_einsum=True``) adds ``(x² + z²) + y²``, ``np.linalg.norm`` adds in order.
    """
    order = list(range(len(components)))
    if like_einsum and len(order) == 3:
        order = [0, 2, 1]
    total = components[order[0]] * components[order[0]]
    for d in order[1:]:
        total += components[d] * components[d]
    return total


def as_slice(indices: np.ndarray) -> slice | np.ndarray:
    """Consecutive indices as a slice (indexing by it gives views), others unchanged."""
    if len(indices) and (np.diff(indices) == 1).all():
        return slice(int(indices[0]), int(indices[-1]) + 1)
    return indices
