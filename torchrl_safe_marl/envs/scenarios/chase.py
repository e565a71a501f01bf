"""Predator–prey among static obstacles, what mpe2's chasing games share.

mpe2's ``simple_tag`` and ``simple_world_comm`` (:mod:`.tag`, :mod:`.world_comm`) have
the same two teams: agents ``0 .. P−1`` are the adversaries (the pursuers, slower and
larger), ``P .. P+E−1`` the good agents (the evaders, faster); each agent has its own
radius, acceleration (mpe2's per-agent ``accel``, the force per unit action) and
speed limit. A :class:`Chase` part, which both scenarios hold (with an
:class:`.obstacle_field.ObstacleField` and a
:class:`.neighbour_constraints.CollisionConstraints`), holds what follows from that
once: who caught whom, the distances between the teams, the collisions, constraints
and metrics.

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

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import Constraints, Teams
from torchrl_safe_marl.envs.scenarios.constraints import pair_collisions
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints
from torchrl_safe_marl.envs.scenarios.obstacle_field import ObstacleField
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.world import World

ADVERSARY, GOOD = "adversary", "agent"  # mpe2's agent names (adversary_0, agent_0, …)
Pair = tuple[float, float]  # a property of the adversaries, then of the good agents
Color = tuple[float, float, float]


class Chase:
    """Adversaries chase good agents among static obstacles, a scenario's part.

    Args:
        name: the scenario's name (for the error message).
        n_adversaries: number of adversaries ``P``, at least 1.
        n_good: number of good agents ``E``, at least 1.
        size, accel, max_speed: the adversaries' and the good agents' radius, force per
            unit action and speed limit.
        catch_reward: the adversaries' reward per catch, the good agent's loss.
        terminate_on_success: end the episode when every good agent is caught at once
            (mpe2 ``simple_tag``'s ``terminate_on_success``).
        adversary_color, good_color: the teams' colours.

    Raises:
        ValueError: for a team without agents.
    """

    def __init__(
        self,
        name: str,
        n_adversaries: int,
        n_good: int,
        size: Pair,
        accel: Pair,
        max_speed: Pair,
        catch_reward: float,
        terminate_on_success: bool,
        adversary_color: Color = (0.85, 0.35, 0.35),
        good_color: Color = (0.35, 0.85, 0.35),
    ) -> None:
        if int(n_adversaries) < 1 or int(n_good) < 1:
            raise ValueError(
                f"{name} needs at least one adversary and one good agent, "
                f"got {n_adversaries}, {n_good}"
            )
        self.teams = Teams(int(n_adversaries), int(n_good))
        is_adversary = self.teams.is_adversary  # [N]
        self.agent_size = np.where(is_adversary, *size)  # [N]
        self.agent_accel = np.where(is_adversary, *accel)  # [N]
        self.agent_max_speed = np.where(is_adversary, *max_speed)  # [N]
        self.catch_reward = float(catch_reward)
        self.terminate_on_success = terminate_on_success
        self.adversary_color, self.good_color = adversary_color, good_color
        self._team_mates = self.teams.team_mates  # [N, N]

    def collision_constraints(
        self,
        n_constraint_agents: int | None,
        n_constraint_obstacles: int | None,
        constraint_margin: float,
        n_obstacles: int,
    ) -> CollisionConstraints:
        """Constraints against the nearest team mates (``min(2, max(P, E) − 1)`` by
        default) and obstacles."""
        return CollisionConstraints(
            n_constraint_agents,
            n_constraint_obstacles,
            constraint_margin,
            agent_partners=max(self.teams.n_adversaries, self.teams.n_good) - 1,
            n_obstacles=n_obstacles,
        )

    def place_agents(
        self,
        world: World,
        env_ids: np.ndarray,
        rng: np.random.Generator,
        obstacles: ObstacleField,
    ) -> None:
        """Agents uniform in ``[-1, 1]``, obstacles in ``[-0.9, 0.9]`` (mpe2's boxes), all
        kept apart so that an episode starts without collisions, at rest."""
        n_agents = self.teams.n_agents
        num_reset, largest = len(env_ids), float(self.agent_size.max())
        agents = place_apart(rng, num_reset, n_agents, -1.0, 1.0, world.dim_p, 2 * largest)
        placed = obstacles.place(rng, -0.9, 0.9, largest, avoid=agents)
        world.pos[env_ids, :n_agents] = agents
        world.pos[env_ids[:, None], obstacles.idx[None, :]] = placed
        world.vel[env_ids] = 0.0

    # ---- dynamics ------------------------------------------------------------------
    def action_force(self, action: np.ndarray) -> np.ndarray:
        return self.agent_accel[None, :, None] * action  # mpe2 per-agent sensitivity

    # ---- per-step quantities ---------------------------------------------------------
    def caught(self, world: World) -> np.ndarray:
        """Whether adversary ``p`` overlaps good agent ``e``, ``[B, P, E]``."""
        teams = self.teams
        return world.memo(
            "caught", lambda: pair_collisions(world, teams.adversaries, teams.good_agents)
        )

    def catch_counts(self, world: World) -> tuple[np.ndarray, np.ndarray]:
        """Catches of the whole team, ``[B]``, and adversaries overlapping each good
        agent, ``[B, E]``, as floats (the catch terms of mpe2's rewards)."""
        caught = self.caught(world).astype(np.float64)
        return caught.sum(axis=(1, 2)), caught.sum(axis=1)

    def chase_distances(self, world: World) -> np.ndarray:
        """Distance of every adversary to every good agent, ``[B, P, E]``."""
        teams = self.teams
        return world.memo(
            "chase_distances", lambda: world.distances(teams.adversaries, teams.good_agents)
        )

    def collisions(self, world: World, obstacles: ObstacleField) -> np.ndarray:
        """Team mates and obstacles each agent overlaps, ``[B, N]``."""

        def compute() -> np.ndarray:
            agents = slice(0, self.teams.n_agents)
            mates = (pair_collisions(world, agents, agents) & self._team_mates).sum(axis=-1)
            return mates + obstacles.collisions(world)

        return world.memo("collisions", compute)

    def constraints(
        self, world: World, collision: CollisionConstraints, obstacles: ObstacleField
    ) -> Constraints:
        """Each agent against its nearest team mates, then its nearest obstacles."""
        return collision.constraints(
            world, self.agent_accel, obstacle_idx=obstacles.idx, agent_pairs=self._team_mates
        )

    def all_caught(self, world: World) -> np.ndarray:
        """Whether every good agent is overlapped by an adversary, ``[B]``."""
        return self.caught(world).any(axis=1).all(axis=1)

    def info(self, world: World, obstacles: ObstacleField) -> dict[str, np.ndarray]:
        """``catches``, ``collisions``, ``distance`` and ``success`` (module docstring)."""
        caught = self.caught(world)  # [B, P, E]
        chase = self.chase_distances(world)
        n_adversaries = self.teams.n_adversaries
        adversary_success = np.repeat(self.all_caught(world)[:, None], n_adversaries, axis=1)
        catches = np.concatenate([caught.sum(axis=2), caught.sum(axis=1)], axis=1)
        return {
            "catches": catches.astype(np.float64),
            "collisions": self.collisions(world, obstacles).astype(np.float64),
            "distance": np.concatenate([chase.min(axis=2), chase.min(axis=1)], axis=1),
            "success": np.concatenate([adversary_success, ~caught.any(axis=1)], axis=1).astype(
                np.float64
            ),
        }

    def terminated(self, world: World) -> np.ndarray:
        """Every good agent caught, with ``terminate_on_success``, ``[B]``."""
        if self.terminate_on_success:
            return self.all_caught(world)
        return np.zeros(world.num_envs, dtype=bool)

    def paint(self, colors: np.ndarray) -> np.ndarray:
        """``colors`` ``[E, 3]`` with the teams in their colours (in place)."""
        colors[self.teams.adversaries] = self.adversary_color
        colors[self.teams.good_agents] = self.good_color
        return colors
