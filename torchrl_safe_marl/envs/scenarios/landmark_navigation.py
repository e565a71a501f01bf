"""Landmarks to cover, the part that :mod:`.navigation` and :mod:`.obstacles` share.

The task of mpe2's ``simple_spread`` (``mpe2/simple_spread/simple_spread.py``): ``N``
agents, entities ``0 .. N−1``, cover ``L`` landmarks, entities ``N .. N+L−1`` (any agent
may take any landmark). A :class:`LandmarkNavigation` part, which both scenarios hold,
keeps what they have in common once: the landmark indices and distances, the coverage
``T_s = −Σ_l min_j ‖p_j − p_l‖`` and the success test, the observation of the landmarks
and of the other agents (full or local), the ``local_ratio`` reward::

    r_i = (1 − local_ratio) · T_s
          + local_ratio · (−collision_penalty · #{j ≠ i : ‖p_i − p_j‖ < r_i + r_j})

and the ``distance`` and ``success`` metrics. A scenario adds what it has more (the
obstacles' entities, observation slots, penalty and collisions) beside the part's.

The part draws nothing: each scenario draws its start in its own order (navigation all
entities at once, as mpe2; obstacles the agents, the landmarks, then the obstacles), so
that each keeps its own random stream.
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import every_agent, non_negative, other_agents
from torchrl_safe_marl.envs.scenarios.constraints import overlap_counts
from torchrl_safe_marl.envs.scenarios.local_observation import (
    LocalObservation,
    pairwise_distances,
    without_self,
)
from torchrl_safe_marl.envs.scenarios.observation_layout import ObservationLayout
from torchrl_safe_marl.envs.world import World

CAPTURE_RADIUS = 0.1  # mpe2 simple_spread Scenario.CAPTURE_RADIUS


class LandmarkNavigation:
    """``N`` agents cover ``L`` landmarks, entities ``N .. N+L−1``, a scenario's part.

    Args:
        n_agents: number of agents ``N``.
        n_landmarks: number of landmarks ``L``, default ``N``.
        local_ratio: weight of the local collision penalty against the global
            coverage reward, in ``[0, 1]``.
        collision_penalty: reward penalty per collision with another agent, before
            ``local_ratio`` (0 takes the collisions out of the reward).
        include_comm: end the observation with mpe2's zero communication slots, two
            per observed other agent.
        terminate_on_success: the episode ends when every landmark is covered.

    Raises:
        ValueError: for ``local_ratio`` outside ``[0, 1]`` or a negative
            ``collision_penalty``.

    Examples:
        >>> part = LandmarkNavigation(3, None, local_ratio=0.5, collision_penalty=1.0)
        >>> part.n_landmarks, part.landmark_slice
        (3, slice(3, 6, None))
    """

    def __init__(
        self,
        n_agents: int,
        n_landmarks: int | None,
        local_ratio: float,
        collision_penalty: float,
        include_comm: bool = True,
        terminate_on_success: bool = False,
    ) -> None:
        if not 0.0 <= local_ratio <= 1.0:
            raise ValueError(f"local_ratio must be in [0, 1], got {local_ratio}")
        self.n_agents = int(n_agents)
        self.n_landmarks = self.n_agents if n_landmarks is None else int(n_landmarks)
        self.local_ratio = float(local_ratio)
        self.collision_penalty = non_negative("collision_penalty", collision_penalty)
        self.include_comm = include_comm
        self.terminate_on_success = terminate_on_success
        self.others = other_agents(self.n_agents)  # [N, N-1], mpe2's observation order

    @property
    def landmark_slice(self) -> slice:
        """Entity indices of the landmarks."""
        return slice(self.n_agents, self.n_agents + self.n_landmarks)

    # ---- per-step quantities, memoised on the world ------------------------------------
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
        """``−T_s``: Σ over landmarks of the nearest agent's distance, ``[B]``."""
        return world.memo(
            "coverage_distance", lambda: self.landmark_distances(world).min(axis=1).sum(axis=-1)
        )

    def agent_collisions(self, world: World) -> np.ndarray:
        """Number of other agents each agent overlaps, ``[B, N]``."""
        agents = slice(0, self.n_agents)
        return world.memo("agent_collisions", lambda: overlap_counts(world, agents))

    def covered(self, world: World) -> np.ndarray:
        """Whether every landmark has an agent within the capture radius, ``[B]``."""
        return (self.landmark_distances(world).min(axis=1) < CAPTURE_RADIUS).all(axis=-1)

    # ---- observation -------------------------------------------------------------------
    def full_observation_layout(self, n_entities: int, dim_p: int) -> ObservationLayout:
        """``[v_i, p_i, p_l − p_i for every landmark, p_j − p_i for every other agent,
        zeros for their communication]`` as rows of the world's state (mpe2
        ``simple_spread`` ``Scenario.observation``); a scenario may append blocks."""
        agents = np.arange(self.n_agents)[:, None]
        layout = ObservationLayout(self.n_agents, n_entities, dim_p)
        layout.velocities(agents).positions(agents)
        layout.positions(np.arange(self.n_agents, self.n_agents + self.n_landmarks), relative=True)
        layout.positions(self.others, relative=True)
        if self.include_comm:  # one slot of two per other agent
            layout.zeros(self.n_agents - 1)
        return layout

    def local_observation_parts(self, world: World, local: LocalObservation) -> list[np.ndarray]:
        """The parts of the local observation with ``local``'s options, each ``[B, N, k]``,
        in the full layout's order: the landmarks and agents observed (nearest first in
        ``"compact"`` mode), the communication slots of the agents observed."""
        pos, vel = world.agent_pos, world.agent_vel  # [B, N, D]
        num_envs, n_agents = world.num_envs, self.n_agents
        landmarks = world.pos[:, self.landmark_slice]  # [B, L, D]
        landmark_slots = local.landmark_slots(self.landmark_distances(world))
        landmark_rel = landmark_slots.offsets(landmarks, pos)  # [B, N, S_l, D]
        agent_slots = local.agent_slots(self.other_agent_distances(world))
        other_rel = agent_slots.relabel(self.others).offsets(pos, pos)  # [B, N, S_a, D]
        parts = [
            vel,
            pos,
            landmark_rel.reshape(num_envs, n_agents, -1),
            other_rel.reshape(num_envs, n_agents, -1),
        ]
        if self.include_comm:
            parts.append(np.zeros((num_envs, n_agents, 2 * agent_slots.n_slots)))
        return parts

    # ---- reward, metrics, termination ----------------------------------------------------
    def reward(self, world: World) -> np.ndarray:
        """The coverage and agent-collision reward of the module docstring, ``[B, N]``."""
        global_reward = -self.coverage_distance(world)  # [B]
        local_reward = -self.collision_penalty * self.agent_collisions(world)  # [B, N]
        return (1.0 - self.local_ratio) * global_reward[:, None] + self.local_ratio * local_reward

    def info(self, world: World, collisions: np.ndarray) -> dict[str, np.ndarray]:
        """``collisions`` (the scenario's count ``[B, N]``), ``distance`` (``−T_s``) and
        ``success`` (every landmark covered), each ``[B, N]``."""
        return {
            "collisions": collisions.astype(np.float64),
            "distance": every_agent(self.coverage_distance(world), self.n_agents),
            "success": every_agent(self.covered(world), self.n_agents),
        }

    def terminated(self, world: World) -> np.ndarray:
        """Every landmark covered where ``terminate_on_success``, else never, ``[B]``."""
        if self.terminate_on_success:
            return self.covered(world)
        return np.zeros(world.num_envs, dtype=bool)
