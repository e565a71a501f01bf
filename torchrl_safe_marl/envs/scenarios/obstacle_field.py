"""A field of static obstacles, the part that the obstacle scenarios share, written once.

The obstacles of every scenario are ``M`` static, colliding discs of one radius, the
last entities of the world (:func:`.base.entity_layout`: agents, then marks such as
landmarks or targets, then obstacles). Each obstacle scenario (obstacles, formation,
tag, uav, unicycle) used to repeat their parameters (``n_obstacles``,
``obstacle_size``, ``n_constraint_obstacles``) and checks, their entity indices, their
placement clear of the other entities, their collision count and their colour;
:class:`ObstacleField` holds them once, so that the error messages, the random draws
(one :func:`.placement.place_apart` call, after the other entities are drawn) and the
constraints are the same in every scenario.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import Constraints, entity_layout
from torchrl_safe_marl.envs.scenarios.constraints import overlap_counts
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import NeighbourConstraints
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.world import EntitySpec, World

OBSTACLE_COLOR = (0.1, 0.1, 0.1)


class ObstacleField(NeighbourConstraints):
    """A scenario with ``M`` static obstacles after its agents and marks.

    A subclass calls :meth:`_init_obstacles` from its ``__init__`` before
    :meth:`~.NeighbourConstraints._init_neighbour_constraints`, which then checks
    ``n_constraint_obstacles`` against ``M`` (a subclass of a scenario that set its
    agent constraints already, :class:`.Obstacles` of :class:`.Navigation`, calls
    :meth:`~.NeighbourConstraints._init_obstacle_constraints` instead). It sets
    :attr:`n_marks` where it has marks between the agents and the obstacles, builds
    its entities with :meth:`entity_spec` and draws the obstacles with
    :meth:`place_obstacles`; its constraints, collision count and colours include the
    obstacles.
    """

    obstacle_color: ClassVar[tuple[float, float, float]] = OBSTACLE_COLOR
    obstacle_size: float

    def _init_obstacles(self, n_obstacles: int, obstacle_size: float) -> None:
        """Check and set the obstacle count ``M`` and radius.

        Raises:
            ValueError: if ``n_obstacles`` is negative.
        """
        if int(n_obstacles) < 0:
            raise ValueError(f"n_obstacles must be non-negative, got {n_obstacles}")
        self.n_obstacles = int(n_obstacles)
        self.obstacle_size = float(obstacle_size)

    @property
    def n_marks(self) -> int:
        """Number of static, non-colliding entities between the agents and the obstacles."""
        return 0

    @property
    def obstacle_idx(self) -> np.ndarray:
        """Entity indices of the obstacles, ``[M]`` (after the agents and the marks)."""
        start = self.n_agents + self.n_marks
        return np.arange(start, start + self.n_obstacles)

    def entity_spec(self, agent_size: float | np.ndarray, **options) -> EntitySpec:
        """Agents, :attr:`n_marks` marks, then the obstacles (:func:`.base.entity_layout`).

        Args:
            agent_size: agent radius, one for all or ``[N]``.
            **options: ``mark_size``, ``agent_max_speed`` of ``entity_layout``.
        """
        return entity_layout(
            self.n_agents,
            agent_size,
            n_marks=self.n_marks,
            n_obstacles=self.n_obstacles,
            obstacle_size=self.obstacle_size,
            **options,
        )

    def place_obstacles(
        self,
        rng: np.random.Generator,
        low: float | Sequence[float],
        high: float | Sequence[float],
        agent_size: float,
        avoid: np.ndarray,
    ) -> np.ndarray:
        """Obstacle positions uniform in ``[low, high]``, clear of ``avoid`` and of each other.

        Args:
            rng: the random generator.
            low: lower corner of the box, a scalar or ``[D]``.
            high: upper corner of the box, a scalar or ``[D]``.
            agent_size: the (largest) agent radius: obstacles are drawn at least
                ``agent_size + obstacle_size`` from the entities of ``avoid``.
            avoid: positions ``[b, F, D]`` drawn before (agents, marks).

        Returns:
            Positions ``[b, M, D]`` (:func:`.placement.place_apart`).
        """
        num_reset, _, dim_p = avoid.shape
        return place_apart(
            rng,
            num_reset,
            self.n_obstacles,
            low,
            high,
            dim_p,
            agent_size + self.obstacle_size,
            avoid=avoid,
        )

    def obstacle_collisions(self, world: World) -> np.ndarray:
        """Number of obstacles each agent overlaps, ``[B, N]``."""
        return world.memo("obstacle_collisions", lambda: overlap_counts(world, self.obstacle_idx))

    def neighbour_constraints(
        self, world: World, force_jacobian: np.ndarray | float | None, **options
    ) -> Constraints:
        return super().neighbour_constraints(
            world,
            force_jacobian,
            obstacle_idx=self.obstacle_idx,
            n_constraint_obstacles=self.n_constraint_obstacles,
            **options,
        )

    def entity_colors(self, world: World) -> np.ndarray:
        colors = super().entity_colors(world)
        colors[self.obstacle_idx] = self.obstacle_color
        return colors

    def extra_repr(self) -> str:
        return f"n_agents={self.n_agents}, n_obstacles={self.n_obstacles}"
