"""Agents that each travel to a target of their own, among static obstacles.

The layout and the per-step quantities shared by :mod:`.uav` and :mod:`.unicycle`:
the world holds the ``N`` agents, then one target per agent (agent ``i``'s target is
entity ``N + i``; static, not colliding), then ``M`` static obstacles.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import other_agents
from torchrl_safe_marl.envs.scenarios.constraints import overlap_counts
from torchrl_safe_marl.envs.scenarios.obstacle_field import (  # noqa: F401 - colour re-exported
    OBSTACLE_COLOR,
    ObstacleField,
)
from torchrl_safe_marl.envs.world import EntitySpec, World

TARGET_COLOR = (0.6, 0.6, 0.95)


class TargetScenario(ObstacleField):
    """Base of the scenarios where every agent has its own target.

    Args:
        n_agents: number of agents ``N`` (and of targets).
        n_obstacles: number of static obstacles ``M``.
        obstacle_size: obstacle radius.
        n_constraint_agents: other agents each agent has a collision constraint for,
            default ``min(2, N − 1)``.
        n_constraint_obstacles: obstacles each agent has a collision constraint for,
            default ``min(2, M)``.
        constraint_margin: clearance added to the sum of radii in the constraints.
        capture_radius: distance to the target that counts as reached.
    """

    target_size: ClassVar[float]  # radius of a target (it does not collide)

    def __init__(
        self,
        n_agents: int,
        n_obstacles: int,
        obstacle_size: float,
        n_constraint_agents: int | None,
        n_constraint_obstacles: int | None,
        constraint_margin: float,
        capture_radius: float,
    ) -> None:
        super().__init__(n_agents)
        self._init_obstacles(n_obstacles, obstacle_size)
        self._init_neighbour_constraints(
            n_constraint_agents, n_constraint_obstacles, constraint_margin
        )
        self.capture_radius = float(capture_radius)
        self._others = other_agents(self.n_agents)  # [N, N-1]

    @property
    def target_slice(self) -> slice:
        return slice(self.n_agents, 2 * self.n_agents)

    @property
    def n_marks(self) -> int:
        return self.n_agents  # the obstacles come after the agents and their targets

    def entities(self, agent_size: float, agent_max_speed: float) -> EntitySpec:
        """Agents, their targets, obstacles (:meth:`.ObstacleField.entity_spec`)."""
        return self.entity_spec(
            agent_size, mark_size=self.target_size, agent_max_speed=agent_max_speed
        )

    # ---- per-step quantities -------------------------------------------------------------
    def to_target(self, world: World) -> np.ndarray:
        """Vector from each agent to its target, ``[B, N, D]``."""
        return world.pos[:, self.target_slice] - world.agent_pos

    def goals(self, world: World) -> np.ndarray:
        """Each agent's target, ``[B, N, D]`` (a view of the world's state)."""
        return world.pos[:, self.target_slice]

    def target_distance(self, world: World) -> np.ndarray:
        """Distance of every agent to its own target, ``[B, N]``."""
        return world.memo("target_distance", lambda: np.linalg.norm(self.to_target(world), axis=-1))

    def collisions(self, world: World) -> np.ndarray:
        """Number of agents and obstacles each agent overlaps, ``[B, N]``."""

        def compute() -> np.ndarray:
            with_agents = overlap_counts(world, slice(0, self.n_agents))
            return with_agents + self.obstacle_collisions(world)

        return world.memo("collisions", compute)

    def entity_colors(self, world: World) -> np.ndarray:
        colors = super().entity_colors(world)
        colors[self.target_slice] = TARGET_COLOR
        return colors
