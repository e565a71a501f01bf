"""Cooperative navigation: mpe2's ``simple_spread_v4`` on the batched world.

``N`` agents (radius 0.15) must cover ``N`` landmarks while avoiding each other
(mpe2 ``mpe2/simple_spread/simple_spread.py``). Observation of agent ``i``, as in mpe2::

    [v_i (D), p_i (D), p_l − p_i for every landmark (L·D),
     p_j − p_i for every other agent j in agent order ((N−1)·D),
     communication of the other agents ((N−1)·2, zeros: the agents are silent)]

With mpe2's partial-observability options (``num_agent_neighbors``,
``num_landmark_neighbors``, ``radius``, ``knn_mode``; :mod:`.local_observation`) the
landmark, other-agent and communication parts hold only the observed entities:
``knn_mode="compact"`` gives ``num_landmark_neighbors`` landmark slots and
``num_agent_neighbors`` agent (and communication) slots, nearest first and zero
padded, so that the size does not depend on ``N``; ``"masked"`` keeps the layout
above with zeros for the entities not observed.

Reward (mpe2 ``SimpleEnv._execute_world_step`` with ``local_ratio``)::

    r_i = (1 − local_ratio) · (−Σ_l min_j ‖p_j − p_l‖)
          + local_ratio · (−collision_penalty · #{j ≠ i : ‖p_i − p_j‖ < r_i + r_j})

(mpe2: ``collision_penalty = 1``; 0 leaves collisions to the cost alone).

The landmarks, coverage, observation, reward and metrics are a
:class:`.LandmarkNavigation` part (:mod:`.landmark_navigation`), which :mod:`.obstacles`
holds too.

Constraints (see :mod:`.constraints`): the ``n_constraint_agents`` nearest other agents.
Positions are drawn as in mpe2, each uniform in ``[-1, 1]``, so an episode may start
with agents overlapping; ``spawn_apart=True`` redraws agents closer than
``2 · agent_size`` (:func:`.placement.place_apart`), so that every episode starts in
the safe set, as a safety study needs.
Cost (:meth:`.Scenario.cost`): the number of other agents the agent overlaps, the
``collisions`` metric (there is no boundary).
Info: ``collisions`` (other agents overlapped), ``distance`` (Σ over landmarks of the
nearest agent's distance, the same for every agent), ``success`` (every landmark
within 0.1 of an agent, mpe2's capture radius).
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import (
    Constraints,
    Scenario,
    entity_layout,
    part_attribute,
)
from torchrl_safe_marl.envs.scenarios.landmark_navigation import LandmarkNavigation
from torchrl_safe_marl.envs.scenarios.local_observation import KNNMode, LocalObservation
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints
from torchrl_safe_marl.envs.scenarios.observation_layout import ObservationLayout
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.world import World


class Navigation(Scenario):
    """Cooperative navigation (simple spread): a :class:`.LandmarkNavigation` part, its
    constraints a :class:`.CollisionConstraints` part.

    Args:
        n_agents: number of agents ``N`` (and of landmarks unless given).
        n_landmarks: number of landmarks, default ``N``.
        local_ratio: weight of the local collision penalty against the global
            coverage reward (mpe2 default 0.5).
        collision_penalty: reward penalty per collision, before ``local_ratio``
            (mpe2: 1; 0 takes the collisions out of the reward, not out of the cost).
        agent_size: agent radius (mpe2: 0.15).
        n_constraint_agents: other agents each agent has a collision constraint for,
            default ``min(2, N − 1)``.
        constraint_margin: clearance added to the sum of radii in the constraints.
        include_comm: keep mpe2's zero communication slots in the observation so
            that it matches mpe2's layout exactly.
        terminate_on_success: end the episode when every landmark is covered.
        spawn_apart: start the agents at least ``2 · agent_size`` apart (mpe2 does not).
        num_agent_neighbors: observe only this many other agents, the nearest
            (mpe2 ``simple_spread_v4``'s option; ``None``: all of them).
        num_landmark_neighbors: observe only this many landmarks, the nearest
            (``None``: all of them).
        radius: observe only the agents and landmarks within this distance
            (``None``: no limit).
        knn_mode: ``"compact"``: the observed entities nearest first, zero padded to
            the counts above; ``"masked"``: the full layout, zeros for the entities
            not observed (see :mod:`.local_observation`).

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("navigation", n_agents=3)
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> scenario.observation(world).shape
        (2, 3, 18)
        >>> local = make_scenario("navigation", n_agents=10, num_agent_neighbors=3,
        ...                       num_landmark_neighbors=3)
        >>> world = local.make_world(num_envs=2)
        >>> local.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> local.observation(world).shape
        (2, 10, 22)
    """

    name = "navigation"
    n_landmarks = part_attribute("navigation", "n_landmarks")
    landmark_slice = part_attribute("navigation", "landmark_slice")
    local_ratio = part_attribute("navigation", "local_ratio")
    collision_penalty = part_attribute("navigation", "collision_penalty")
    include_comm = part_attribute("navigation", "include_comm")
    terminate_on_success = part_attribute("navigation", "terminate_on_success")
    n_constraint_agents = part_attribute("collision", "n_constraint_agents")
    n_constraint_obstacles = part_attribute("collision", "n_constraint_obstacles")
    constraint_margin = part_attribute("collision", "constraint_margin")

    def __init__(
        self,
        n_agents: int = 3,
        n_landmarks: int | None = None,
        local_ratio: float = 0.5,
        collision_penalty: float = 1.0,
        agent_size: float = 0.15,
        n_constraint_agents: int | None = None,
        constraint_margin: float = 0.0,
        include_comm: bool = True,
        terminate_on_success: bool = False,
        spawn_apart: bool = False,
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
        self.collision = CollisionConstraints(
            n_constraint_agents, None, constraint_margin, agent_partners=self.n_agents - 1
        )
        self.spawn_apart = spawn_apart
        self.local_observation = LocalObservation(
            num_agent_neighbors, num_landmark_neighbors, radius, knn_mode
        )
        self._full_layout: ObservationLayout | None = None  # made by the first observation

    def make_world(self, num_envs: int) -> World:
        spec = entity_layout(self.n_agents, self.agent_size, n_marks=self.n_landmarks)
        return World(num_envs=num_envs, n_agents=self.n_agents, entities=spec, dim_p=self.dim_p)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        """Every entity uniform in ``[−1, 1]^D`` in one draw (mpe2), then the agents
        redrawn apart where ``spawn_apart``."""
        shape = (len(env_ids), world.n_entities, world.dim_p)
        pos = rng.uniform(-1.0, 1.0, shape)
        if self.spawn_apart:
            pos[:, : self.n_agents] = place_apart(
                rng, len(env_ids), self.n_agents, -1.0, 1.0, world.dim_p, 2 * self.agent_size
            )
        world.pos[env_ids] = pos
        world.vel[env_ids] = 0.0

    def collisions(self, world: World) -> np.ndarray:
        return self.navigation.agent_collisions(world)

    def constraints(self, world: World) -> Constraints:
        return self.collision.constraints(world, self.force_gain(world))

    def observation(self, world: World) -> np.ndarray:
        """mpe2 ``simple_spread`` ``Scenario.observation``, for every agent at once."""
        if not self.local_observation.is_full:
            parts = self.navigation.local_observation_parts(world, self.local_observation)
            return np.concatenate(parts, axis=-1, dtype=np.float32)
        if self._full_layout is None:
            self._full_layout = self.navigation.full_observation_layout(
                world.n_entities, self.dim_p
            )
        return self._full_layout.evaluate(world)

    def reward(self, world: World) -> np.ndarray:
        return self.navigation.reward(world)

    def info(self, world: World) -> dict[str, np.ndarray]:
        return self.navigation.info(world, self.collisions(world))

    def terminated(self, world: World) -> np.ndarray:
        return self.navigation.terminated(world)
