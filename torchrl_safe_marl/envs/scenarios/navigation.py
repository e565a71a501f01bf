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
    every_agent,
    non_negative,
    other_agents,
    part_attribute,
)
from torchrl_safe_marl.envs.scenarios.constraints import overlap_counts
from torchrl_safe_marl.envs.scenarios.local_observation import (
    KNNMode,
    LocalObservation,
    pairwise_distances,
    without_self,
)
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints
from torchrl_safe_marl.envs.scenarios.observation_layout import ObservationLayout
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.world import World

CAPTURE_RADIUS = 0.1  # mpe2 simple_spread Scenario.CAPTURE_RADIUS


class Navigation(Scenario):
    """Cooperative navigation (simple spread); its constraints a
    :class:`.CollisionConstraints` part.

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
        if not 0.0 <= local_ratio <= 1.0:
            raise ValueError(f"local_ratio must be in [0, 1], got {local_ratio}")
        self.n_landmarks = self.n_agents if n_landmarks is None else int(n_landmarks)
        self.local_ratio = float(local_ratio)
        self.collision_penalty = non_negative("collision_penalty", collision_penalty)
        self.agent_size = float(agent_size)
        self.collision = CollisionConstraints(
            n_constraint_agents, None, constraint_margin, agent_partners=self.n_agents - 1
        )
        self.include_comm = include_comm
        self.terminate_on_success = terminate_on_success
        self.spawn_apart = spawn_apart
        self.local_observation = LocalObservation(
            num_agent_neighbors, num_landmark_neighbors, radius, knn_mode
        )
        self._others = other_agents(self.n_agents)  # [N, N-1], mpe2's observation order
        self._full_layout: ObservationLayout | None = None  # made by the first observation

    @property
    def landmark_slice(self) -> slice:
        return slice(self.n_agents, self.n_agents + self.n_landmarks)

    def make_world(self, num_envs: int) -> World:
        spec = entity_layout(self.n_agents, self.agent_size, n_marks=self.n_landmarks)
        return World(num_envs=num_envs, n_agents=self.n_agents, entities=spec, dim_p=self.dim_p)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        shape = (len(env_ids), world.n_entities, world.dim_p)
        pos = rng.uniform(-1.0, 1.0, shape)
        if self.spawn_apart:
            pos[:, : self.n_agents] = place_apart(
                rng, len(env_ids), self.n_agents, -1.0, 1.0, world.dim_p, 2 * self.agent_size
            )
        world.pos[env_ids] = pos
        world.vel[env_ids] = 0.0

    def landmark_distances(self, world: World) -> np.ndarray:
        """Distance of every agent to every landmark, ``[B, N, L]``."""
        return world.memo(
            "landmark_distances",
            lambda: world.distances(slice(0, self.n_agents), self.landmark_slice),
        )

    def other_agent_distances(self, world: World) -> np.ndarray:
        """Distance of every agent to every other agent in agent order, ``[B, N, N−1]``."""

        def compute() -> np.ndarray:
            pos = world.agent_pos  # [B, N, D]
            return without_self(pairwise_distances(pos, pos))

        return world.memo("other_agent_distances", compute)

    def coverage_distance(self, world: World) -> np.ndarray:
        """Σ over landmarks of the nearest agent's distance, ``[B]``."""
        return world.memo(
            "coverage_distance", lambda: self.landmark_distances(world).min(axis=1).sum(axis=-1)
        )

    def agent_collisions(self, world: World) -> np.ndarray:
        """Number of other agents each agent overlaps, ``[B, N]``."""
        agents = slice(0, self.n_agents)
        return world.memo("agent_collisions", lambda: overlap_counts(world, agents))

    def collisions(self, world: World) -> np.ndarray:
        return self.agent_collisions(world)

    def constraints(self, world: World) -> Constraints:
        return self.collision.constraints(world, self.force_gain(world))

    def observation(self, world: World) -> np.ndarray:
        """mpe2 ``simple_spread`` ``Scenario.observation``, for every agent at once."""
        if not self.local_observation.is_full:
            parts = self.local_observation_parts(world)
            return np.concatenate(parts, axis=-1, dtype=np.float32)
        if self._full_layout is None:
            self._full_layout = self.full_observation_layout(world.n_entities)
        return self._full_layout.evaluate(world)

    def full_observation_layout(self, n_entities: int) -> ObservationLayout:
        """The full observation (module docstring) as rows of the world's state."""
        agents = np.arange(self.n_agents)[:, None]
        layout = ObservationLayout(self.n_agents, n_entities, self.dim_p)
        layout.velocities(agents).positions(agents)
        layout.positions(np.arange(self.n_agents, self.n_agents + self.n_landmarks), relative=True)
        layout.positions(self._others, relative=True)
        if self.include_comm:  # one slot of two per other agent
            layout.zeros(self.n_agents - 1)
        return layout

    def local_observation_parts(self, world: World) -> list[np.ndarray]:
        """The parts of the local observation, each ``[B, N, k]``, in order."""
        pos, vel = world.agent_pos, world.agent_vel  # [B, N, D]
        num_envs, n_agents = world.num_envs, self.n_agents
        landmarks = world.pos[:, self.landmark_slice]  # [B, L, D]
        local = self.local_observation
        landmark_slots = local.landmark_slots(self.landmark_distances(world))
        landmark_rel = landmark_slots.offsets(landmarks, pos)  # [B, N, S_l, D]
        agent_slots = local.agent_slots(self.other_agent_distances(world))
        other_rel = agent_slots.relabel(self._others).offsets(pos, pos)  # [B, N, S_a, D]
        parts = [
            vel,
            pos,
            landmark_rel.reshape(num_envs, n_agents, -1),
            other_rel.reshape(num_envs, n_agents, -1),
        ]
        if self.include_comm:
            parts.append(np.zeros((num_envs, n_agents, 2 * agent_slots.n_slots)))
        return parts

    def reward(self, world: World) -> np.ndarray:
        global_reward = -self.coverage_distance(world)  # [B]
        local_reward = -self.collision_penalty * self.agent_collisions(world)  # [B, N]
        return (1.0 - self.local_ratio) * global_reward[:, None] + self.local_ratio * local_reward

    def covered(self, world: World) -> np.ndarray:
        """Whether every landmark has an agent within the capture radius, ``[B]``."""
        return (self.landmark_distances(world).min(axis=1) < CAPTURE_RADIUS).all(axis=-1)

    def info(self, world: World) -> dict[str, np.ndarray]:
        return {
            "collisions": self.collisions(world).astype(np.float64),
            "distance": every_agent(self.coverage_distance(world), self.n_agents),
            "success": every_agent(self.covered(world), self.n_agents),
        }

    def terminated(self, world: World) -> np.ndarray:
        if self.terminate_on_success:
            return self.covered(world)
        return super().terminated(world)
