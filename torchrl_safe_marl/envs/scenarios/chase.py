"""Predator–prey among static obstacles, what mpe2's chasing games share.

mpe2's ``simple_tag`` and ``simple_world_comm`` (:mod:`.tag`, :mod:`.world_comm`) have
the same two teams: agents ``0 .. P−1`` are the adversaries (the pursuers, slower and
larger), ``P .. P+E−1`` the good agents (the evaders, faster); each agent has its own
radius, acceleration (mpe2's per-agent ``accel``, the force per unit action) and
speed limit. :class:`Chase` holds what follows from that once: who caught whom, the
distances between the teams, the collisions, constraints and metrics.

A catch (an adversary overlapping a good agent, mpe2's ``is_collision``) is the
adversaries' goal and the good agents' loss, not a safety violation. So each agent is
constrained only against its ``n_constraint_agents`` nearest *team mates* (slots beyond
its team's size are inactive, ``constraints.ABSENT_VALUE``), then its
``n_constraint_obstacles`` nearest obstacles, and its cost (:meth:`.Scenario.cost`) is
the number of team mates and obstacles it overlaps, the ``collisions`` metric.
Info: ``catches`` (adversary: good agents it overlaps; good agent: adversaries
overlapping it), ``collisions``, ``distance`` (to the nearest agent of the other
team), ``success`` (adversary: every good agent caught at once; good agent: not caught).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import AdversariesFirst, Constraints
from torchrl_safe_marl.envs.scenarios.constraints import pair_collisions
from torchrl_safe_marl.envs.scenarios.obstacle_field import ObstacleField
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.world import World

ADVERSARY, GOOD = "adversary", "agent"  # mpe2's agent names (adversary_0, agent_0, …)
Pair = tuple[float, float]  # a property of the adversaries, then of the good agents


class Chase(AdversariesFirst, ObstacleField):
    """Adversaries chase good agents among ``M`` static obstacles.

    Args:
        n_adversaries: number of adversaries ``P``, at least 1.
        n_good: number of good agents ``E``, at least 1.
        n_obstacles: number of obstacles ``M``.
        obstacle_size: obstacle radius.
        size, accel, max_speed: the adversaries' and the good agents' radius, force per
            unit action and speed limit.
        catch_reward: the adversaries' reward per catch, the good agent's loss.
        n_constraint_agents: team mates each agent has a collision constraint for,
            default ``min(2, max(P, E) − 1)``.
        n_constraint_obstacles: obstacles each agent has a collision constraint for,
            default ``min(2, M)``.
        constraint_margin: clearance added to the sum of radii in the constraints.
        terminate_on_success: end the episode when every good agent is caught at once
            (mpe2 ``simple_tag``'s ``terminate_on_success``).

    Raises:
        ValueError: for a team without agents.
    """

    adversary_color: ClassVar[tuple[float, float, float]] = (0.85, 0.35, 0.35)
    good_color: ClassVar[tuple[float, float, float]] = (0.35, 0.85, 0.35)

    def __init__(
        self,
        n_adversaries: int,
        n_good: int,
        n_obstacles: int,
        obstacle_size: float,
        size: Pair,
        accel: Pair,
        max_speed: Pair,
        catch_reward: float,
        n_constraint_agents: int | None,
        n_constraint_obstacles: int | None,
        constraint_margin: float,
        terminate_on_success: bool,
    ) -> None:
        if int(n_adversaries) < 1 or int(n_good) < 1:
            raise ValueError(
                f"{self.name} needs at least one adversary and one good agent, "
                f"got {n_adversaries}, {n_good}"
            )
        super().__init__(int(n_adversaries) + int(n_good))
        self._init_obstacles(n_obstacles, obstacle_size)
        self.n_adversaries, self.n_good = int(n_adversaries), int(n_good)
        self.is_adversary = np.arange(self.n_agents) < self.n_adversaries  # [N]
        self.agent_size = np.where(self.is_adversary, *size)  # [N]
        self.agent_accel = np.where(self.is_adversary, *accel)  # [N]
        self.agent_max_speed = np.where(self.is_adversary, *max_speed)  # [N]
        self.catch_reward = float(catch_reward)
        self._init_neighbour_constraints(
            n_constraint_agents,
            n_constraint_obstacles,
            constraint_margin,
            agent_partners=max(self.n_adversaries, self.n_good) - 1,
        )
        self.terminate_on_success = terminate_on_success
        self._team_mates = self.is_adversary[:, None] == self.is_adversary[None, :]  # [N, N]

    def place_agents(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        """Agents uniform in ``[-1, 1]``, obstacles in ``[-0.9, 0.9]`` (mpe2's boxes), all
        kept apart so that an episode starts without collisions, at rest."""
        num_reset, largest = len(env_ids), float(self.agent_size.max())
        agents = place_apart(rng, num_reset, self.n_agents, -1.0, 1.0, world.dim_p, 2 * largest)
        obstacles = self.place_obstacles(rng, -0.9, 0.9, largest, avoid=agents)
        world.pos[env_ids, : self.n_agents] = agents
        world.pos[env_ids[:, None], self.obstacle_idx[None, :]] = obstacles
        world.vel[env_ids] = 0.0

    # ---- dynamics ------------------------------------------------------------------
    def action_force(self, world: World, action: np.ndarray) -> np.ndarray:
        return self.agent_accel[None, :, None] * action  # mpe2 per-agent sensitivity

    def force_gain(self, world: World) -> np.ndarray:
        return self.agent_accel  # [N]

    # ---- per-step quantities ---------------------------------------------------------
    def caught(self, world: World) -> np.ndarray:
        """Whether adversary ``p`` overlaps good agent ``e``, ``[B, P, E]``."""
        return world.memo(
            "caught", lambda: pair_collisions(world, self.adversaries, self.good_agents)
        )

    def catch_counts(self, world: World) -> tuple[np.ndarray, np.ndarray]:
        """Catches of the whole team, ``[B]``, and adversaries overlapping each good
        agent, ``[B, E]``, as floats (the catch terms of mpe2's rewards)."""
        caught = self.caught(world).astype(np.float64)
        return caught.sum(axis=(1, 2)), caught.sum(axis=1)

    def chase_distances(self, world: World) -> np.ndarray:
        """Distance of every adversary to every good agent, ``[B, P, E]``."""
        return world.memo(
            "chase_distances", lambda: world.distances(self.adversaries, self.good_agents)
        )

    def collisions(self, world: World) -> np.ndarray:
        """Team mates and obstacles each agent overlaps, ``[B, N]``."""

        def compute() -> np.ndarray:
            agents = slice(0, self.n_agents)
            mates = (pair_collisions(world, agents, agents) & self._team_mates).sum(axis=-1)
            return mates + self.obstacle_collisions(world)

        return world.memo("collisions", compute)

    def constraints(self, world: World) -> Constraints:
        return self.neighbour_constraints(
            world, self.force_gain(world), agent_pairs=self._team_mates
        )

    def all_caught(self, world: World) -> np.ndarray:
        """Whether every good agent is overlapped by an adversary, ``[B]``."""
        return self.caught(world).any(axis=1).all(axis=1)

    def info(self, world: World) -> dict[str, np.ndarray]:
        caught = self.caught(world)  # [B, P, E]
        chase = self.chase_distances(world)
        adversary_success = np.repeat(self.all_caught(world)[:, None], self.n_adversaries, axis=1)
        catches = np.concatenate([caught.sum(axis=2), caught.sum(axis=1)], axis=1)
        return {
            "catches": catches.astype(np.float64),
            "collisions": self.collisions(world).astype(np.float64),
            "distance": np.concatenate([chase.min(axis=2), chase.min(axis=1)], axis=1),
            "success": np.concatenate([adversary_success, ~caught.any(axis=1)], axis=1).astype(
                np.float64
            ),
        }

    def terminated(self, world: World) -> np.ndarray:
        if self.terminate_on_success:
            return self.all_caught(world)
        return super().terminated(world)

    def entity_colors(self, world: World) -> np.ndarray:
        colors = super().entity_colors(world)
        colors[self.adversaries] = self.adversary_color
        colors[self.good_agents] = self.good_color
        return colors
