"""The collision-constraint parameters that every scenario shares, written once.

Every scenario constrains each agent against its ``n_constraint_agents`` nearest other
agents and its ``n_constraint_obstacles`` nearest obstacles, with the clearance
``constraint_margin`` added to the sum of radii (:func:`.constraints.collision_constraints`).
The scenarios used to repeat these parameters, their checks and the call that passes
them on; :class:`NeighbourConstraints` holds them once, so that the defaults
(``min(2, available)``), the error messages (``n_constraint_agents=9 must be in [0, 2]``)
and the constraints are the same in every scenario.
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import Constraints, Scenario
from torchrl_safe_marl.envs.scenarios.constraints import collision_constraints, neighbour_count
from torchrl_safe_marl.envs.world import World


class NeighbourConstraints(Scenario):
    """A scenario whose agents are constrained against their nearest agents and obstacles.

    A subclass calls :meth:`_init_neighbour_constraints` from its ``__init__`` and gets
    :meth:`constraints` (override it to add walls or to restrict the agent pairs,
    passing the options on to :meth:`neighbour_constraints`). A scenario without
    obstacles has ``n_obstacles = 0`` and so no obstacle constraints;
    :class:`.obstacle_field.ObstacleField` adds the obstacles.
    """

    n_obstacles: int = 0
    n_constraint_agents: int
    n_constraint_obstacles: int
    constraint_margin: float

    def _init_neighbour_constraints(
        self,
        n_constraint_agents: int | None,
        n_constraint_obstacles: int | None,
        constraint_margin: float,
        *,
        agent_partners: int | None = None,
    ) -> None:
        """Check and set the counts (default ``min(2, available)``) and the margin.

        Args:
            n_constraint_agents: other agents each agent is constrained against.
            n_constraint_obstacles: obstacles each agent is constrained against (of the
                ``n_obstacles`` set before this call).
            constraint_margin: clearance added to the sum of radii.
            agent_partners: how many other agents an agent may be constrained against,
                default ``N − 1``.

        Raises:
            ValueError: for a count outside ``[0, available]``.
        """
        available = self.n_agents - 1 if agent_partners is None else agent_partners
        self.n_constraint_agents = neighbour_count(
            "n_constraint_agents", n_constraint_agents, available
        )
        self._init_obstacle_constraints(n_constraint_obstacles)
        self.constraint_margin = float(constraint_margin)

    def _init_obstacle_constraints(self, n_constraint_obstacles: int | None) -> None:
        """Check and set ``n_constraint_obstacles`` against ``n_obstacles``."""
        self.n_constraint_obstacles = neighbour_count(
            "n_constraint_obstacles", n_constraint_obstacles, self.n_obstacles
        )

    def neighbour_constraints(
        self, world: World, force_jacobian: np.ndarray | float | None, **options
    ) -> Constraints:
        """:func:`.constraints.collision_constraints` with this scenario's counts and margin.

        Args:
            world: the batched world.
            force_jacobian: ``∂F/∂a``, a force gain, or ``None`` (as there).
            **options: further arguments of ``collision_constraints`` (``boundary``,
                ``agent_pairs``, the obstacles).
        """
        return collision_constraints(
            world,
            force_jacobian,
            n_constraint_agents=self.n_constraint_agents,
            margin=self.constraint_margin,
            **options,
        )

    def constraints(self, world: World) -> Constraints:
        return self.neighbour_constraints(world, self.force_gain(world))
