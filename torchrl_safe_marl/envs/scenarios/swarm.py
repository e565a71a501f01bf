"""Swarm navigation at constant density: every agent to its own goal, any number of agents.

The 2-D task of the swarm papers (GCBF, Zhang et al. CoRL 2023; GCBF+, T-RO 2024,
``DoubleIntegrator``): ``N`` agents of radius ``agent_size`` (0.05), each with a goal
of its own, in a square arena whose side grows with ``N`` so that the density stays
``density`` agents per unit area (default 0.5: GCBF+'s 8 agents in a 4 × 4 square)::

    L = sqrt(N / density),   the arena [−L/2, L/2]².

Starts and goals are drawn uniformly, at least ``min_separation`` apart (starts from
starts, goals from goals); with ``max_travel`` each goal lies within ``±max_travel``
of its start on each axis (GCBF+'s option), so that the time to goal does not grow
with the arena. Optional static disc obstacles (``n_obstacles``) are drawn clear of
both.

Dynamics: the particle world's double integrator (mpe2 integration with damping,
:mod:`~torchrl_safe_marl.envs.world`), with GCBF+'s time step ``dt = 0.03`` and its
speed limit ``max_speed = 0.5``; the action ``a ∈ [−1, 1]²`` is the force
``accel · a``. The damping (0.1 a step) keeps a coasting agent's path finite
(``v·dt/damping``, 0.15 at full speed): the collision constraints of
:mod:`.constraints` are written on it.

Observation of agent ``i`` (its size does not depend on ``N``)::

    [v_i (2), g_i − p_i (2),
     for each of the num_agent_neighbors nearest other agents within radius:
         p_j − p_i (2), v_j − v_i (2), 1 (seen)            — zeros for an empty slot,
     for each of the num_obstacle_neighbors nearest obstacles: p_o − p_i (2), 1 (seen)]

Reward of agent ``i`` for a step from distance ``d_prev`` to ``d`` to its goal::

    r_i = progress_reward · (d_prev − d) + reach_reward · [d < goal_radius]
          − collision_penalty · collisions_i

Constraints: the ``n_constraint_agents`` nearest agents and ``n_constraint_obstacles``
nearest obstacles (:mod:`.constraints`), then, with ``speed_limit``, the speed limit
of :mod:`.speed_limit`.

Cost (:meth:`.Scenario.cost`): the agents and obstacles the agent overlaps. Info:
``collisions``, ``distance`` (to the goal), ``reached`` (within ``goal_radius``; the
per-agent reach and success rates of :mod:`~torchrl_safe_marl.training.metrics`
read it at the episode's end) and ``success`` (the same flag, the metric every
scenario has). The goals are published as ``(group, "goal")``.

Neighbours (observation, collisions, constraints, contacts) come from k-d trees
above :data:`~torchrl_safe_marl.envs.neighbours.TREE_MIN_POINTS` agents, from all
pairs below: the same values either way.
"""

from __future__ import annotations

import math

import numpy as np

from torchrl_safe_marl.envs.neighbours import k_nearest, use_tree
from torchrl_safe_marl.envs.scenarios.base import (
    Constraints,
    Scenario,
    non_negative,
    other_agents,
    part_attribute,
    positive,
)
from torchrl_safe_marl.envs.scenarios.constraints import agent_candidates
from torchrl_safe_marl.envs.scenarios.local_observation import nearest_first, pairwise_distances
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints
from torchrl_safe_marl.envs.scenarios.obstacle_field import OBSTACLE_COLOR, ObstacleField  # noqa: F401 - colour re-exported
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.scenarios.speed_limit import speed_limit_constraints
from torchrl_safe_marl.envs.scenarios.targets import TARGET_COLOR, Targets  # noqa: F401 - colour re-exported
from torchrl_safe_marl.envs.world import World


def arena_side(n_agents: int, density: float) -> float:
    """Side ``L = sqrt(N / density)`` of the square that holds ``N`` agents at ``density``.

    Examples:
        >>> arena_side(8, 0.5)
        4.0
        >>> arena_side(1024, 0.5)
        45.254833995939045
    """
    return math.sqrt(n_agents / density)


class Swarm(Scenario):
    """Swarm navigation at constant density (module docstring).

    Args:
        n_agents: number of agents ``N``.
        density: agents per unit area; the arena's side is ``sqrt(N / density)``.
        max_travel: each goal within ``±max_travel`` of its start on each axis
            (``None``: anywhere in the arena).
        agent_size: agent radius.
        min_separation: least distance between two starts and between two goals.
        n_obstacles: number of static disc obstacles ``M``.
        obstacle_size: obstacle radius.
        dt: time step.
        damping: velocity damping per step.
        accel: force at ``|a| = 1``.
        max_speed: speed limit.
        goal_radius: distance to the goal that counts as reached.
        progress_reward: reward per unit of distance travelled toward the goal.
        reach_reward: reward per step spent within ``goal_radius``.
        collision_penalty: reward penalty per agent or obstacle overlapped (0: in the
            cost only).
        n_constraint_agents: nearest other agents each agent has a collision
            constraint for, default ``min(6, N − 1)``.
        n_constraint_obstacles: nearest obstacles with a constraint, default ``min(2, M)``.
        constraint_margin: clearance added to the sum of radii in the constraints.
        num_agent_neighbors: other agents in the observation, the nearest.
        num_obstacle_neighbors: obstacles in the observation, the nearest
            (default ``min(2, M)``).
        radius: only agents and obstacles within this distance are seen (``None``:
            any distance).
        speed_limit: with a value, ``2·D`` more constraints an agent, each axis of its
            next velocity within ``±speed_limit`` (:mod:`.speed_limit`), after the
            collision constraints; ``None``: none.

    Raises:
        ValueError: for a bad ``density``, ``max_travel`` or other value, naming it.

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("swarm", n_agents=8)
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> scenario.observation(world).shape
        (2, 8, 24)
        >>> float(np.abs(world.agent_pos).max()) <= 2.0  # the 4 × 4 arena of 8 agents
        True
    """

    name = "swarm"
    target_size = 0.05
    n_obstacles = part_attribute("obstacles", "n_obstacles")
    obstacle_size = part_attribute("obstacles", "obstacle_size")
    obstacle_idx = part_attribute("obstacles", "idx")
    n_constraint_agents = part_attribute("collision", "n_constraint_agents")
    n_constraint_obstacles = part_attribute("collision", "n_constraint_obstacles")
    constraint_margin = part_attribute("collision", "constraint_margin")
    target_slice = part_attribute("targets", "target_slice")
    capture_radius = part_attribute("targets", "capture_radius")

    def __init__(
        self,
        n_agents: int = 8,
        density: float = 0.5,
        max_travel: float | None = 2.0,
        agent_size: float = 0.05,
        min_separation: float = 0.2,
        n_obstacles: int = 0,
        obstacle_size: float = 0.1,
        dt: float = 0.03,
        damping: float = 0.1,
        accel: float = 2.0,
        max_speed: float = 0.5,
        goal_radius: float = 0.1,
        progress_reward: float = 10.0,
        reach_reward: float = 0.1,
        collision_penalty: float = 1.0,
        n_constraint_agents: int | None = None,
        n_constraint_obstacles: int | None = None,
        constraint_margin: float = 0.0,
        num_agent_neighbors: int = 4,
        num_obstacle_neighbors: int | None = None,
        radius: float | None = None,
        speed_limit: float | None = None,
    ) -> None:
        if int(n_agents) < 2:
            raise ValueError(f"n_agents must be at least 2 for a swarm, got {n_agents}")
        if n_constraint_agents is None:
            n_constraint_agents = min(6, int(n_agents) - 1)
        super().__init__(n_agents)
        self.obstacles = ObstacleField(n_obstacles, obstacle_size, first=2 * self.n_agents)
        self.collision = CollisionConstraints(
            n_constraint_agents,
            n_constraint_obstacles,
            constraint_margin,
            agent_partners=self.n_agents - 1,
            n_obstacles=self.n_obstacles,
        )
        self.targets = Targets(self.n_agents, self.target_size, goal_radius)
        self._others = other_agents(self.n_agents)  # [N, N-1]
        self.density = positive("density", density)
        self.max_travel = positive("max_travel", max_travel, allow_none=True)
        self.agent_size = positive("agent_size", agent_size)
        self.min_separation = non_negative("min_separation", min_separation)
        self.dt = positive("dt", dt)
        self.damping = positive("damping", damping)
        if self.damping >= 1:
            raise ValueError(f"damping must be in (0, 1), got {damping}")
        self.accel = positive("accel", accel)
        self.max_speed = positive("max_speed", max_speed)
        self.progress_reward = non_negative("progress_reward", progress_reward)
        self.reach_reward = non_negative("reach_reward", reach_reward)
        self.collision_penalty = non_negative("collision_penalty", collision_penalty)
        if int(num_agent_neighbors) < 1 or int(num_agent_neighbors) > self.n_agents - 1:
            raise ValueError(
                f"num_agent_neighbors must be in [1, {self.n_agents - 1}], got {num_agent_neighbors}"
            )
        self.num_agent_neighbors = int(num_agent_neighbors)
        if num_obstacle_neighbors is None:
            num_obstacle_neighbors = min(2, self.n_obstacles)
        if not 0 <= int(num_obstacle_neighbors) <= self.n_obstacles:
            raise ValueError(
                f"num_obstacle_neighbors must be in [0, {self.n_obstacles}], "
                f"got {num_obstacle_neighbors}"
            )
        self.num_obstacle_neighbors = int(num_obstacle_neighbors)
        self.radius = positive("radius", radius, allow_none=True)
        self.speed_limit = positive("speed_limit", speed_limit, allow_none=True)
        self.side = arena_side(self.n_agents, self.density)
        self.prev_distance = np.zeros((0, self.n_agents))  # [B, N] before the last step
        self._last_distance = np.zeros((0, self.n_agents))  # [B, N] at the last seen state

    def make_world(self, num_envs: int) -> World:
        spec = self.obstacles.entity_spec(
            self.n_agents,
            self.agent_size,
            mark_size=self.target_size,
            agent_max_speed=self.max_speed,
        )
        self.prev_distance = np.zeros((num_envs, self.n_agents))
        self._last_distance = np.zeros((num_envs, self.n_agents))
        return World(
            num_envs=num_envs,
            n_agents=self.n_agents,
            entities=spec,
            dim_p=self.dim_p,
            dt=self.dt,
            damping=self.damping,
        )

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        num_reset, half = len(env_ids), self.side / 2.0
        starts = place_apart(rng, num_reset, self.n_agents, -half, half, 2, self.min_separation)
        low, high = -half, half
        if self.max_travel is not None:  # each goal's own box around its start
            low = np.maximum(starts - self.max_travel, -half)
            high = np.minimum(starts + self.max_travel, half)
        goals = place_apart(rng, num_reset, self.n_agents, low, high, 2, self.min_separation)
        avoid = np.concatenate([starts, goals], axis=1)
        obstacles = self.obstacles.place(rng, -half, half, self.agent_size, avoid)
        world.pos[env_ids] = np.concatenate([starts, goals, obstacles], axis=1)
        world.vel[env_ids] = 0.0
        distance = np.linalg.norm(goals - starts, axis=-1)  # [b, N]
        self.prev_distance[env_ids] = distance
        self._last_distance[env_ids] = distance

    def after_step(self, world: World) -> None:
        self.prev_distance = self._last_distance
        self._last_distance = self.target_distance(world).copy()

    # ---- the parts' per-step quantities ----------------------------------------------
    def to_target(self, world: World) -> np.ndarray:
        """Vector from each agent to its target, ``[B, N, D]``."""
        return self.targets.to_target(world)

    def goals(self, world: World) -> np.ndarray:
        """Each agent's target, ``[B, N, D]`` (a view of the world's state)."""
        return self.targets.goals(world)

    def target_distance(self, world: World) -> np.ndarray:
        """Distance of every agent to its own target, ``[B, N]``."""
        return self.targets.distance(world)

    def collisions(self, world: World) -> np.ndarray:
        """Number of agents and obstacles each agent overlaps, ``[B, N]``."""
        return self.obstacles.collisions_with_agents(world, self.n_agents)

    def entity_colors(self, world: World) -> np.ndarray:
        return self.targets.paint(self.obstacles.paint(super().entity_colors(world)))

    # ---- per-step quantities -------------------------------------------------------------
    def nearest_agents(self, world: World) -> tuple[np.ndarray, np.ndarray]:
        """The ``num_agent_neighbors`` nearest other agents of each agent: their indices
        and distances ``[B, N, k]``, nearest first (equal distances in agent order)."""

        def compute() -> tuple[np.ndarray, np.ndarray]:
            pos, k = world.agent_pos, self.num_agent_neighbors
            if use_tree(self.n_agents, world.neighbour_search):
                forest, first = agent_candidates(world)
                return k_nearest(forest, pos, k, first)
            distance = pairwise_distances(pos, pos)  # [B, N, N]
            distance[:, np.arange(self.n_agents), np.arange(self.n_agents)] = np.inf
            index = nearest_first(distance, k)
            return index, np.take_along_axis(distance, index, -1)

        return world.memo("nearest_agents", compute)

    def observation(self, world: World) -> np.ndarray:
        pos, vel = world.agent_pos, world.agent_vel  # [B, N, 2]
        num_envs, n_agents = world.num_envs, self.n_agents
        envs = np.arange(num_envs)[:, None, None]
        index, distance = self.nearest_agents(world)  # [B, N, k]
        seen = np.ones(distance.shape) if self.radius is None else distance <= self.radius
        seen = seen.astype(np.float64)[..., None]  # [B, N, k, 1]
        neighbours = (
            np.concatenate(
                [pos[envs, index] - pos[:, :, None], vel[envs, index] - vel[:, :, None], seen], -1
            )
            * seen
        )  # [B, N, k, 5], zeros where unseen
        parts = [vel, self.to_target(world), neighbours.reshape(num_envs, n_agents, -1)]
        if self.num_obstacle_neighbors:
            obstacles = world.pos[:, self.obstacle_idx]  # [B, M, 2]
            obstacle_distance = pairwise_distances(pos, obstacles)  # [B, N, M]
            nearest = nearest_first(obstacle_distance, self.num_obstacle_neighbors)
            near = np.take_along_axis(obstacle_distance, nearest, -1)
            visible = np.ones(near.shape) if self.radius is None else near <= self.radius
            visible = visible.astype(np.float64)[..., None]
            offsets = obstacles[envs, nearest] - pos[:, :, None]  # [B, N, m, 2]
            parts.append(
                (np.concatenate([offsets, visible], -1) * visible).reshape(num_envs, n_agents, -1)
            )
        return np.concatenate(parts, axis=-1, dtype=np.float32)

    def constraints(self, world: World) -> Constraints:
        gain = self.force_gain(world)
        collision = self.collision.constraints(world, gain, obstacle_idx=self.obstacle_idx)
        if self.speed_limit is None:
            return collision
        return Constraints.cat(collision, speed_limit_constraints(world, self.speed_limit, gain))

    def reached(self, world: World) -> np.ndarray:
        """Whether each agent is within ``goal_radius`` of its goal, ``[B, N]``."""
        return self.target_distance(world) < self.capture_radius

    def reward(self, world: World) -> np.ndarray:
        progress = self.prev_distance - self.target_distance(world)  # [B, N]
        return (
            self.progress_reward * progress
            + self.reach_reward * self.reached(world)
            - self.collision_penalty * self.collisions(world)
        )

    def info(self, world: World) -> dict[str, np.ndarray]:
        reached = self.reached(world).astype(np.float64)
        return {
            "collisions": self.collisions(world).astype(np.float64),
            "distance": self.target_distance(world),
            "reached": reached,
            "success": reached,
        }

    def extra_repr(self) -> str:
        return (
            f"n_agents={self.n_agents}, n_obstacles={self.n_obstacles}, density={self.density}, side={self.side:.3g}, "
            f"max_travel={self.max_travel}"
        )
