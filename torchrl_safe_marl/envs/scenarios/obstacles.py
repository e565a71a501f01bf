"""Cooperative navigation among static obstacles (seed 001, task 2).

The landmarks of :mod:`.navigation` (its :class:`.LandmarkNavigation` part, which this
scenario holds too) plus ``M`` static obstacles (an :class:`.ObstacleField` part) that
collide with the agents: "the agents need to reach the landmarks without collision with
other agents or obstacles. The agents do not have to occupy a specific landmark and can
choose their own" (seed 001, §5.1). Observation of agent ``i``: the navigation
layout followed by the obstacles::

    [v_i (D), p_i (D), p_l − p_i for every landmark (L·D),
     p_j − p_i for every other agent j in agent order ((N−1)·D),
     zeros for the other agents' communication ((N−1)·2, if include_comm),
     p_o − p_i for every obstacle (M·D)]

With the local-observation options of :class:`.Navigation` (``num_agent_neighbors``,
``num_landmark_neighbors``, ``radius``, ``knn_mode``; :mod:`.local_observation`) the
landmark and agent parts are navigation's, and the obstacles count as landmarks of
their own kind: ``num_landmark_neighbors`` caps the landmarks and, separately, the
obstacles (``radius`` hides both). In ``"compact"`` mode with both counts set the
observation has fixed slot counts, its size independent of ``N`` and ``M``.

Reward, seed 001 eq. (15)–(16) with navigation's ``local_ratio`` weighting::

    r_i = (1 − local_ratio) · T_s + local_ratio · collision_penalty · (C_a(i) + C_o(i)),
    T_s = −Σ_l min_j ‖p_j − p_l‖,
    C_a(i) = −#{agents i overlaps},  C_o(i) = −obstacle_penalty · #{obstacles i overlaps}

(``collision_penalty = 0``: the collisions only in the cost).

Constraints: the ``n_constraint_agents`` nearest other agents, then the
``n_constraint_obstacles`` nearest obstacles (see :mod:`.constraints`).
Cost (:meth:`.Scenario.cost`): the number of agents and obstacles the agent overlaps,
the ``collisions`` metric (there is no boundary).
Info: ``collisions`` (agents and obstacles overlapped), ``obstacle_collisions``,
``distance`` (``−T_s``, the same for every agent), ``success`` (every landmark within
0.1 of an agent). Agents and landmarks are drawn in ``[−1, 1]^D`` as in navigation,
obstacles in ``[−0.9, 0.9]^D`` (mpe2 ``simple_tag``); agents apart from each other
(unless ``spawn_apart=False``) and obstacles apart from both
(:func:`.placement.place_apart`).
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import Constraints, Scenario, part_attribute
from torchrl_safe_marl.envs.scenarios.landmark_navigation import LandmarkNavigation
from torchrl_safe_marl.envs.scenarios.local_observation import (
    KNNMode,
    LocalObservation,
    pairwise_distances,
)
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints
from torchrl_safe_marl.envs.scenarios.observation_layout import ObservationLayout
from torchrl_safe_marl.envs.scenarios.obstacle_field import ObstacleField
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.world import World


class Obstacles(Scenario):
    """Cooperative navigation with static obstacles: a :class:`.LandmarkNavigation` part,
    an :class:`.ObstacleField` part and a :class:`.CollisionConstraints` part.

    Args:
        n_agents: number of agents ``N`` (and of landmarks unless given).
        n_obstacles: number of static obstacles ``M`` (seed 001: 2).
        obstacle_size: obstacle radius (mpe2 ``simple_tag``: 0.2).
        obstacle_penalty: weight of an obstacle collision against an agent collision.
        n_constraint_obstacles: obstacles each agent has a collision constraint for,
            default ``min(2, M)``.
        num_agent_neighbors: observe only this many other agents, the nearest
            (``None``: all of them).
        num_landmark_neighbors: observe only this many landmarks, the nearest, and
            only this many obstacles, the nearest (``None``: all of them).
        radius: observe only the agents, landmarks and obstacles within this distance
            (``None``: no limit).
        knn_mode: ``"compact"`` (nearest first, zero padded) or ``"masked"`` (the full
            layout, zeros for the entities not observed).
        n_landmarks, local_ratio, collision_penalty, agent_size, n_constraint_agents,
            constraint_margin, include_comm, terminate_on_success, spawn_apart: as in
            :class:`.Navigation`; here ``collision_penalty`` weighs agent and obstacle
            collisions alike and ``spawn_apart`` is ``True`` by default.

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("obstacles", n_agents=3, n_obstacles=2)
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> scenario.observation(world).shape
        (2, 3, 22)
        >>> local = make_scenario("obstacles", n_agents=10, n_obstacles=5,
        ...                       num_agent_neighbors=3, num_landmark_neighbors=2)
        >>> world = local.make_world(num_envs=2)
        >>> local.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> local.observation(world).shape
        (2, 10, 24)
    """

    name = "obstacles"
    n_landmarks = part_attribute("navigation", "n_landmarks")
    landmark_slice = part_attribute("navigation", "landmark_slice")
    local_ratio = part_attribute("navigation", "local_ratio")
    collision_penalty = part_attribute("navigation", "collision_penalty")
    include_comm = part_attribute("navigation", "include_comm")
    terminate_on_success = part_attribute("navigation", "terminate_on_success")
    n_obstacles = part_attribute("obstacles", "n_obstacles")
    obstacle_size = part_attribute("obstacles", "obstacle_size")
    obstacle_idx = part_attribute("obstacles", "idx")
    n_constraint_agents = part_attribute("collision", "n_constraint_agents")
    n_constraint_obstacles = part_attribute("collision", "n_constraint_obstacles")
    constraint_margin = part_attribute("collision", "constraint_margin")

    def __init__(
        self,
        n_agents: int = 3,
        n_obstacles: int = 2,
        obstacle_size: float = 0.2,
        obstacle_penalty: float = 1.0,
        n_constraint_obstacles: int | None = None,
        n_landmarks: int | None = None,
        local_ratio: float = 0.5,
        collision_penalty: float = 1.0,
        agent_size: float = 0.15,
        n_constraint_agents: int | None = None,
        constraint_margin: float = 0.0,
        include_comm: bool = True,
        terminate_on_success: bool = False,
        spawn_apart: bool = True,
        num_agent_neighbors: int | None = None,
        num_landmark_neighbors: int | None = None,
        radius: float | None = None,
        knn_mode: KNNMode = "compact",
    ) -> None:
        super().__init__(n_agents)
        self.navigation = LandmarkNavigation(
            self.n_agents,
            n_landmarks,
            local_ratio,
            collision_penalty,
            include_comm=include_comm,
            terminate_on_success=terminate_on_success,
        )
        self.agent_size = float(agent_size)
        self.spawn_apart = spawn_apart
        self.local_observation = LocalObservation(
            num_agent_neighbors, num_landmark_neighbors, radius, knn_mode
        )
        # the obstacles come after the agents and the landmarks
        first = self.n_agents + self.n_landmarks
        self.obstacles = ObstacleField(n_obstacles, obstacle_size, first=first)
        self.obstacle_penalty = float(obstacle_penalty)
        self.collision = CollisionConstraints(
            n_constraint_agents,
            n_constraint_obstacles,
            constraint_margin,
            agent_partners=self.n_agents - 1,
            n_obstacles=self.n_obstacles,
        )
        self._full_layout: ObservationLayout | None = None  # made by the first observation

    def make_world(self, num_envs: int) -> World:
        spec = self.obstacles.entity_spec(self.n_agents, self.agent_size)
        return World(num_envs=num_envs, n_agents=self.n_agents, entities=spec, dim_p=self.dim_p)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        num_reset, dim_p = len(env_ids), world.dim_p
        if self.spawn_apart:
            agents = place_apart(
                rng, num_reset, self.n_agents, -1.0, 1.0, dim_p, 2 * self.agent_size
            )
        else:
            agents = rng.uniform(-1.0, 1.0, (num_reset, self.n_agents, dim_p))
        landmarks = rng.uniform(-1.0, 1.0, (num_reset, self.n_landmarks, dim_p))
        avoid = np.concatenate([agents, landmarks], axis=1)
        obstacles = self.obstacles.place(rng, -0.9, 0.9, self.agent_size, avoid)
        world.pos[env_ids] = np.concatenate([agents, landmarks, obstacles], axis=1)
        world.vel[env_ids] = 0.0

    def observation(self, world: World) -> np.ndarray:
        """Navigation's observation (its part's), then the obstacles' offsets."""
        if not self.local_observation.is_full:
            parts = self.navigation.local_observation_parts(world, self.local_observation)
            parts.append(self.observed_obstacles(world))
            return np.concatenate(parts, axis=-1, dtype=np.float32)
        if self._full_layout is None:
            layout = self.navigation.full_observation_layout(world.n_entities, self.dim_p)
            self._full_layout = layout.positions(self.obstacle_idx, relative=True)
        return self._full_layout.evaluate(world)

    def observed_obstacles(self, world: World) -> np.ndarray:
        """``p_o − p_i`` of the obstacles observed, as landmarks of their own kind
        (nearest first in ``"compact"`` mode), ``[B, N, S_o·D]``."""
        obstacles, pos = world.pos[:, self.obstacle_idx], world.agent_pos  # [B, M, D], [B, N, D]
        slots = self.local_observation.landmark_slots(pairwise_distances(pos, obstacles))
        obstacle_rel = slots.offsets(obstacles, pos)  # [B, N, S_o, D]
        return obstacle_rel.reshape(world.num_envs, self.n_agents, -1)

    def obstacle_collisions(self, world: World) -> np.ndarray:
        """Number of obstacles each agent overlaps, ``[B, N]``."""
        return self.obstacles.collisions(world)

    def collisions(self, world: World) -> np.ndarray:
        def compute() -> np.ndarray:
            return self.navigation.agent_collisions(world) + self.obstacle_collisions(world)

        return world.memo("collisions", compute)

    def constraints(self, world: World) -> Constraints:
        return self.collision.constraints(
            world, self.force_gain(world), obstacle_idx=self.obstacle_idx
        )

    def reward(self, world: World) -> np.ndarray:
        """Navigation's reward (its part's), less the weighted obstacle collisions."""
        penalty = self.obstacle_penalty * self.obstacle_collisions(world)  # [B, N]
        return self.navigation.reward(world) - self.local_ratio * self.collision_penalty * penalty

    def info(self, world: World) -> dict[str, np.ndarray]:
        info = self.navigation.info(world, self.collisions(world))  # agents and obstacles
        info["obstacle_collisions"] = self.obstacle_collisions(world).astype(np.float64)
        return info

    def terminated(self, world: World) -> np.ndarray:
        return self.navigation.terminated(world)

    def entity_colors(self, world: World) -> np.ndarray:
        return self.obstacles.paint(super().entity_colors(world))

    def extra_repr(self) -> str:
        return f"n_agents={self.n_agents}, n_obstacles={self.n_obstacles}"
