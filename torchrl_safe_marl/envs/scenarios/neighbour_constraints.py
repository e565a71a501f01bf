"""The collision-constraint parameters that every scenario shares, written once.

Every scenario constrains each agent against its ``n_constraint_agents`` nearest other
agents and its ``n_constraint_obstacles`` nearest obstacles, with the clearance
``constraint_margin`` added to the sum of radii (:func:`.constraints.collision_constraints`).
The scenarios used to repeat these parameters, their checks and the call that passes
them on; a :class:`CollisionConstraints` part, which each scenario holds, keeps them
once, so that the defaults (``min(2, available)``), the error messages
(``n_constraint_agents=9 must be in [0, 2]``) and the constraints are the same in every
scenario.
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import Constraints
from torchrl_safe_marl.envs.scenarios.constraints import collision_constraints, neighbour_count
from torchrl_safe_marl.envs.world import World


class CollisionConstraints:
    """Each agent constrained against its nearest agents and obstacles, a scenario's part.

    Args:
        n_constraint_agents: other agents each agent is constrained against, default
            ``min(2, agent_partners)``.
        n_constraint_obstacles: obstacles each agent is constrained against, default
            ``min(2, n_obstacles)``.
        constraint_margin: clearance added to the sum of radii.
        agent_partners: how many other agents an agent may be constrained against
            (``N − 1``, or a team's size less one).
        n_obstacles: number of obstacles (0: no obstacle constraints).

    Raises:
        ValueError: for a count outside ``[0, available]`` (the agents' checked first).

    Examples:
        >>> CollisionConstraints(None, None, 0.0, agent_partners=4).n_constraint_agents
        2
        >>> CollisionConstraints(9, None, 0.0, agent_partners=2)
        Traceback (most recent call last):
        ...
        ValueError: n_constraint_agents=9 must be in [0, 2]
    """

    def __init__(
        self,
        n_constraint_agents: int | None,
        n_constraint_obstacles: int | None,
        constraint_margin: float,
        *,
        agent_partners: int,
        n_obstacles: int = 0,
    ) -> None:
        self.n_constraint_agents = neighbour_count(
            "n_constraint_agents", n_constraint_agents, agent_partners
        )
        self.n_constraint_obstacles = neighbour_count(
            "n_constraint_obstacles", n_constraint_obstacles, n_obstacles
        )
        self.constraint_margin = float(constraint_margin)

    def constraints(
        self,
        world: World,
        force_jacobian: np.ndarray | float | None,
        obstacle_idx: np.ndarray | None = None,
        **options,
    ) -> Constraints:
        """:func:`.constraints.collision_constraints` with these counts and margin.

        Args:
            world: the batched world.
            force_jacobian: ``∂F/∂a``, a force gain, or ``None`` (as there).
            obstacle_idx: entity indices of the obstacles ``[M]`` (``None``: none).
            **options: further arguments of ``collision_constraints`` (``boundary``,
                ``agent_pairs``).
        """
        return collision_constraints(
            world,
            force_jacobian,
            n_constraint_agents=self.n_constraint_agents,
            obstacle_idx=obstacle_idx,
            n_constraint_obstacles=0 if obstacle_idx is None else self.n_constraint_obstacles,
            margin=self.constraint_margin,
            **options,
        )
