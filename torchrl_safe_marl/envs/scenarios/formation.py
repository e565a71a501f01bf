"""Formation control: agents form a random shape (seed 001, tasks 3 and 4).

"The third task is to enable agents to form a shape, which is randomly initialized
by specifying the edges between agents in each episode [...] The fourth task adds
obstacles to the third task setting [...] Meanwhile the agents should not go out of
the boundary" (seed 001, §5.1). Each episode draws a target shape (``N`` points in
``[−shape_size, shape_size]^D``, at least ``3·agent_size`` apart) and a connected
edge set on it: a random spanning tree plus every other pair with probability
``edge_prob``. An edge ``(k, j)`` asks for the distance ``‖e_kj‖`` the two points
have in the shape; where the formation sits is free.

Observation of agent ``i``::

    [v_i (D), p_i (D),
     for every other agent j in agent order: p_j − p_i (D), edge flag (1), ‖e_ij‖ or 0 (1)
         ((N−1)·(D+2)),
     p_o − p_i for every obstacle (M·D),
     L − p_i,d and L + p_i,d for every axis d (2·D, with a boundary only)]

Reward, seed 001 eq. (15) and (17)::

    R(i) = T_f(i) + collision_penalty · (C_a(i) + C_o(i)) + B(i),
    T_f(i) = −(1/N) Σ_{j ∈ N^i} | ‖p_i − p_j‖ − ‖e_ij‖ |,
    C_a(i) = −agent_penalty · #{agents i overlaps},
    C_o(i) = −obstacle_penalty · #{obstacles i overlaps},
    B(i) = −Σ_d bound(|p_i,d| / L)   (mpe2 ``simple_tag``'s bound, with a boundary only)

so ``R(i) = 0`` exactly when every edge has its length, nothing overlaps and the
agents keep inside ``0.9·L`` (``collision_penalty = 0``: collisions only in the cost).

Cost (:meth:`.Scenario.cost`): the number of agents and obstacles the agent overlaps
(the ``collisions`` metric), plus 1 while it reaches past the boundary,
``|p_i,d| + r > L`` on some axis (the ``out_of_bounds`` metric, with a boundary only).

Constraints (see :mod:`.constraints`): the ``n_constraint_agents`` nearest other agents,
the ``n_constraint_obstacles`` nearest obstacles, and with a boundary the ``2·D`` walls.
Info: ``collisions`` (agents and obstacles overlapped), ``distance`` (mean
``| ‖p_i − p_j‖ − ‖e_ij‖ |`` over the agent's edges), ``success`` (every edge of the
world within ``tolerance`` of its length), and with a boundary ``out_of_bounds``.
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import (
    Constraints,
    Scenario,
    every_agent,
    non_negative,
    other_agents,
    part_attribute,
)
from torchrl_safe_marl.envs.scenarios.constraints import overlap_counts
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints
from torchrl_safe_marl.envs.scenarios.obstacle_field import ObstacleField
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.scenarios.rewards import boundary_penalty
from torchrl_safe_marl.envs.world import World


class Formation(Scenario):
    """Form a randomly drawn shape, avoiding each other, obstacles and the boundary.

    Its obstacles are an :class:`.ObstacleField` part, its constraints a
    :class:`.CollisionConstraints` part.

    The scenario keeps the shape of each world (``shape``, ``edges``,
    ``target_length``) as its own state, so one instance drives one world.

    Args:
        n_agents: number of agents ``N`` (at least 2; seed 001: 3).
        n_obstacles: number of static obstacles ``M`` (seed 001 task 4: 2).
        obstacle_size: obstacle radius (mpe2 ``simple_tag``: 0.2).
        boundary: half-width ``L`` of the arena, or ``None`` for none (task 3).
        agent_size: agent radius.
        shape_size: half-width of the box the target shape is drawn in.
        edge_prob: probability of each edge beyond the spanning tree.
        agent_penalty: cost of overlapping another agent.
        obstacle_penalty: cost of overlapping an obstacle.
        collision_penalty: weight of both collision terms in the reward (0: the
            collisions count in the cost only).
        n_constraint_agents: other agents each agent has a collision constraint for,
            default ``min(2, N − 1)``.
        n_constraint_obstacles: obstacles each agent has a collision constraint for,
            default ``min(2, M)``.
        constraint_margin: clearance added to the sum of radii in the constraints.
        tolerance: edge-length error below which the formation counts as formed.

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("formation", n_agents=3, n_obstacles=2, boundary=1.0)
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> scenario.observation(world).shape
        (2, 3, 20)
    """

    name = "formation"
    n_obstacles = part_attribute("obstacles", "n_obstacles")
    obstacle_size = part_attribute("obstacles", "obstacle_size")
    obstacle_idx = part_attribute("obstacles", "idx")
    n_constraint_agents = part_attribute("collision", "n_constraint_agents")
    n_constraint_obstacles = part_attribute("collision", "n_constraint_obstacles")
    constraint_margin = part_attribute("collision", "constraint_margin")

    def __init__(
        self,
        n_agents: int = 3,
        n_obstacles: int = 0,
        obstacle_size: float = 0.2,
        boundary: float | None = None,
        agent_size: float = 0.1,
        shape_size: float = 0.5,
        edge_prob: float = 0.5,
        agent_penalty: float = 1.0,
        obstacle_penalty: float = 1.0,
        collision_penalty: float = 1.0,
        n_constraint_agents: int | None = None,
        n_constraint_obstacles: int | None = None,
        constraint_margin: float = 0.0,
        tolerance: float = 0.05,
    ) -> None:
        super().__init__(n_agents)
        if self.n_agents < 2:
            raise ValueError(f"a formation needs at least 2 agents, got {n_agents}")
        self.obstacles = ObstacleField(n_obstacles, obstacle_size, first=self.n_agents)
        if boundary is not None and boundary <= agent_size:
            raise ValueError(f"boundary={boundary} must exceed agent_size={agent_size}")
        if not 0.0 <= edge_prob <= 1.0:
            raise ValueError(f"edge_prob must be in [0, 1], got {edge_prob}")
        self.boundary = None if boundary is None else float(boundary)
        self.agent_size = float(agent_size)
        self.shape_size = float(shape_size)
        self.edge_prob = float(edge_prob)
        self.agent_penalty = float(agent_penalty)
        self.obstacle_penalty = float(obstacle_penalty)
        self.collision_penalty = non_negative("collision_penalty", collision_penalty)
        self.collision = CollisionConstraints(
            n_constraint_agents,
            n_constraint_obstacles,
            constraint_margin,
            agent_partners=self.n_agents - 1,
            n_obstacles=self.n_obstacles,
        )
        self.tolerance = float(tolerance)
        self._others = other_agents(self.n_agents)  # [N, N-1]
        self.shape = np.zeros((0, self.n_agents, self.dim_p))  # [B, N, D] target shape
        self.edges = np.zeros((0, self.n_agents, self.n_agents), dtype=bool)  # [B, N, N]
        self.target_length = np.zeros((0, self.n_agents, self.n_agents))  # [B, N, N]

    @property
    def arena(self) -> float:
        """Half-width of the box where episodes start (the boundary, else 1)."""
        return 1.0 if self.boundary is None else self.boundary

    def make_world(self, num_envs: int) -> World:
        spec = self.obstacles.entity_spec(self.n_agents, self.agent_size)
        self.shape = np.zeros((num_envs, self.n_agents, self.dim_p))
        self.edges = np.zeros((num_envs, self.n_agents, self.n_agents), dtype=bool)
        self.target_length = np.zeros((num_envs, self.n_agents, self.n_agents))
        return World(num_envs=num_envs, n_agents=self.n_agents, entities=spec, dim_p=self.dim_p)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        num_reset, dim_p = len(env_ids), world.dim_p
        reach = self.arena - self.agent_size
        agents = place_apart(
            rng, num_reset, self.n_agents, -reach, reach, dim_p, 2.0 * self.agent_size
        )
        obstacles = self.obstacles.place(
            rng, -0.9 * self.arena, 0.9 * self.arena, self.agent_size, avoid=agents
        )
        world.pos[env_ids] = np.concatenate([agents, obstacles], axis=1)
        world.vel[env_ids] = 0.0
        shape = place_apart(
            rng,
            num_reset,
            self.n_agents,
            -self.shape_size,
            self.shape_size,
            dim_p,
            3.0 * self.agent_size,
        )
        self.shape[env_ids] = shape - shape.mean(axis=1, keepdims=True)
        edges = self._random_edges(num_reset, rng)  # [b, N, N]
        delta = shape[:, :, None, :] - shape[:, None, :, :]  # [b, N, N, D]
        self.edges[env_ids] = edges
        self.target_length[env_ids] = np.where(edges, np.linalg.norm(delta, axis=-1), 0.0)

    def _random_edges(self, num_reset: int, rng: np.random.Generator) -> np.ndarray:
        """A random spanning tree plus each other pair with ``edge_prob``, ``[b, N, N]``."""
        n_agents = self.n_agents
        rows = np.arange(num_reset)
        order = rng.permuted(np.tile(np.arange(n_agents), (num_reset, 1)), axis=1)  # [b, N]
        tree = np.zeros((num_reset, n_agents, n_agents), dtype=bool)
        for k in range(1, n_agents):  # agent order[k] joins a random agent placed before it
            parent = order[rows, rng.integers(0, k, num_reset)]
            tree[rows, order[:, k], parent] = True
        extra = np.triu(rng.random((num_reset, n_agents, n_agents)) < self.edge_prob, k=1)
        edges = tree | extra
        return edges | edges.transpose(0, 2, 1)

    # ---- per-step quantities -------------------------------------------------------------
    def edge_error(self, world: World) -> np.ndarray:
        """``| ‖p_i − p_j‖ − ‖e_ij‖ |`` on the edges, 0 elsewhere, ``[B, N, N]``."""

        def compute() -> np.ndarray:
            agents = slice(0, self.n_agents)
            error = np.abs(world.distances(agents, agents) - self.target_length)
            return np.where(self.edges, error, 0.0)

        return world.memo("edge_error", compute)

    def agent_collisions(self, world: World) -> np.ndarray:
        """Number of other agents each agent overlaps, ``[B, N]``."""
        agents = slice(0, self.n_agents)
        return world.memo("agent_collisions", lambda: overlap_counts(world, agents))

    def obstacle_collisions(self, world: World) -> np.ndarray:
        """Number of obstacles each agent overlaps, ``[B, N]``."""
        return self.obstacles.collisions(world)

    def collisions(self, world: World) -> np.ndarray:
        return world.memo(
            "collisions", lambda: self.agent_collisions(world) + self.obstacle_collisions(world)
        )

    def out_of_bounds(self, world: World) -> np.ndarray:
        """Whether an agent reaches past the boundary, ``[B, N]`` (with a boundary only)."""
        return world.memo(
            "out_of_bounds",
            lambda: (np.abs(world.agent_pos) + self.agent_size > self.boundary).any(axis=-1),
        )

    def cost(self, world: World) -> np.ndarray:
        if self.boundary is None:
            return super().cost(world)
        return super().cost(world) + self.out_of_bounds(world)

    def observation(self, world: World) -> np.ndarray:
        pos, vel = world.agent_pos, world.agent_vel  # [B, N, D]
        num_envs, n_agents = world.num_envs, self.n_agents
        rows = np.arange(n_agents)[:, None]
        other_rel = pos[:, self._others, :] - pos[:, :, None, :]  # [B, N, N-1, D]
        edge_flag = self.edges[:, rows, self._others]  # [B, N, N-1]
        length = self.target_length[:, rows, self._others]  # [B, N, N-1]
        others = np.concatenate([other_rel, edge_flag[..., None], length[..., None]], axis=-1)
        obstacle_rel = world.pos[:, None, self.obstacle_idx, :] - pos[:, :, None, :]  # [B, N, M, D]
        parts = [
            vel,
            pos,
            others.reshape(num_envs, n_agents, -1),
            obstacle_rel.reshape(num_envs, n_agents, -1),
        ]
        if self.boundary is not None:
            wall_distance = np.stack([self.boundary - pos, self.boundary + pos], axis=-1)
            parts.append(wall_distance.reshape(num_envs, n_agents, -1))  # +x, −x, +y, −y, …
        return np.concatenate(parts, axis=-1)

    def reward(self, world: World) -> np.ndarray:
        formation = -self.edge_error(world).sum(axis=-1) / self.n_agents  # T_f, [B, N]
        agent_weight = self.collision_penalty * self.agent_penalty
        obstacle_weight = self.collision_penalty * self.obstacle_penalty
        reward = (
            formation
            - agent_weight * self.agent_collisions(world)
            - obstacle_weight * self.obstacle_collisions(world)
        )
        if self.boundary is not None:
            reward = reward - boundary_penalty(world.agent_pos, self.boundary)
        return reward

    def constraints(self, world: World) -> Constraints:
        return self.collision.constraints(
            world, self.force_gain(world), obstacle_idx=self.obstacle_idx, boundary=self.boundary
        )

    def formed(self, world: World) -> np.ndarray:
        """Whether every edge is within ``tolerance`` of its length, ``[B]``."""
        return (self.edge_error(world) < self.tolerance).all(axis=(1, 2))

    def info(self, world: World) -> dict[str, np.ndarray]:
        degree = self.edges.sum(axis=-1)  # [B, N], at least 1 (spanning tree)
        info = {
            "collisions": self.collisions(world).astype(np.float64),
            "distance": self.edge_error(world).sum(axis=-1) / np.maximum(degree, 1),
            "success": every_agent(self.formed(world), self.n_agents),
        }
        if self.boundary is not None:
            info["out_of_bounds"] = self.out_of_bounds(world).astype(np.float64)
        return info

    def entity_colors(self, world: World) -> np.ndarray:
        return self.obstacles.paint(super().entity_colors(world))

    def extra_repr(self) -> str:
        return f"n_agents={self.n_agents}, n_obstacles={self.n_obstacles}, boundary={self.boundary}"
