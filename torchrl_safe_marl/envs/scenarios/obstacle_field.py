"""A field of static obstacles, the part that the obstacle scenarios share, written once.

The obstacles of every scenario are ``M`` static, colliding discs of one radius, after
the agents and the marks (landmarks, targets) of the world (:func:`.base.entity_layout`:
agents, then marks, then obstacles). Each obstacle scenario (obstacles, formation, tag,
world_comm, swarm, uav, unicycle) used to repeat their parameters (``n_obstacles``,
``obstacle_size``) and checks, their entity indices, their placement clear of the other
entities, their collision count and their colour; an :class:`ObstacleField` part, which
each of them holds, keeps them once, so that the error messages, the random draws (one
:func:`.placement.place_apart` call, after the other entities are drawn) and the
collision counts are the same in every scenario.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import entity_layout
from torchrl_safe_marl.envs.scenarios.constraints import overlap_counts
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.world import EntitySpec, World

OBSTACLE_COLOR = (0.1, 0.1, 0.1)


class ObstacleField:
    """``M`` static obstacles of one radius, entities ``first .. first + M − 1``.

    Args:
        n_obstacles: number of obstacles ``M``.
        obstacle_size: obstacle radius.
        first: entity index of the first obstacle (the agents and marks before it).
        color: RGB colour of the obstacles.

    Raises:
        ValueError: if ``n_obstacles`` is negative.

    Examples:
        >>> ObstacleField(2, 0.2, first=5).idx
        array([5, 6])
    """

    def __init__(
        self,
        n_obstacles: int,
        obstacle_size: float,
        first: int,
        color: tuple[float, float, float] = OBSTACLE_COLOR,
    ) -> None:
        if int(n_obstacles) < 0:
            raise ValueError(f"n_obstacles must be non-negative, got {n_obstacles}")
        self.n_obstacles = int(n_obstacles)
        self.obstacle_size = float(obstacle_size)
        self.first = int(first)
        self.color = color

    @property
    def idx(self) -> np.ndarray:
        """Entity indices of the obstacles, ``[M]``."""
        return np.arange(self.first, self.first + self.n_obstacles)

    def entity_spec(self, n_agents: int, agent_size: float | np.ndarray, **options) -> EntitySpec:
        """Agents, ``first − n_agents`` marks, then the obstacles (:func:`.base.entity_layout`).

        Args:
            n_agents: number of agents ``N``.
            agent_size: agent radius, one for all or ``[N]``.
            **options: ``mark_size``, ``agent_max_speed`` of ``entity_layout``.
        """
        return entity_layout(
            n_agents,
            agent_size,
            n_marks=self.first - n_agents,
            n_obstacles=self.n_obstacles,
            obstacle_size=self.obstacle_size,
            **options,
        )

    def place(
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

    def collisions(self, world: World) -> np.ndarray:
        """Number of obstacles each agent overlaps, ``[B, N]``."""
        return world.memo("obstacle_collisions", lambda: overlap_counts(world, self.idx))

    def collisions_with_agents(self, world: World, n_agents: int) -> np.ndarray:
        """Number of other agents and obstacles each agent overlaps, ``[B, N]``."""

        def compute() -> np.ndarray:
            return overlap_counts(world, slice(0, n_agents)) + self.collisions(world)

        return world.memo("collisions", compute)

    def paint(self, colors: np.ndarray) -> np.ndarray:
        """``colors`` ``[E, 3]`` with the obstacles in their colour (in place)."""
        colors[self.idx] = self.color
        return colors
