"""A target of its own for every agent, the part that :mod:`.uav`, :mod:`.unicycle` and
:mod:`.swarm` share.

The world holds the ``N`` agents, then one target per agent (agent ``i``'s target is
entity ``N + i``; static, not colliding), then the scenario's ``M`` static obstacles
(:class:`.obstacle_field.ObstacleField`, from entity ``2·N`` on). A :class:`Targets`
part holds the target slice and the per-step quantities on it.
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.world import World

TARGET_COLOR = (0.6, 0.6, 0.95)


class Targets:
    """Agent ``i``'s target is entity ``N + i``.

    Args:
        n_agents: number of agents ``N`` (and of targets).
        target_size: radius of a target (it does not collide).
        capture_radius: distance to the target that counts as reached.

    Examples:
        >>> Targets(3, 0.05, 0.1).target_slice
        slice(3, 6, None)
    """

    def __init__(self, n_agents: int, target_size: float, capture_radius: float) -> None:
        self.n_agents = int(n_agents)
        self.target_size = float(target_size)
        self.capture_radius = float(capture_radius)

    @property
    def target_slice(self) -> slice:
        """Entity indices of the targets."""
        return slice(self.n_agents, 2 * self.n_agents)

    def to_target(self, world: World) -> np.ndarray:
        """Vector from each agent to its target, ``[B, N, D]``."""
        return world.pos[:, self.target_slice] - world.agent_pos

    def goals(self, world: World) -> np.ndarray:
        """Each agent's target, ``[B, N, D]`` (a view of the world's state)."""
        return world.pos[:, self.target_slice]

    def distance(self, world: World) -> np.ndarray:
        """Distance of every agent to its own target, ``[B, N]``."""
        return world.memo("target_distance", lambda: np.linalg.norm(self.to_target(world), axis=-1))

    def reached(self, world: World) -> np.ndarray:
        """Whether each agent is within ``capture_radius`` of its target, ``[B, N]``."""
        return self.distance(world) < self.capture_radius

    def paint(self, colors: np.ndarray) -> np.ndarray:
        """``colors`` ``[E, 3]`` with the targets in their colour (in place)."""
        colors[self.target_slice] = TARGET_COLOR
        return colors
