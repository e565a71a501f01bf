"""Chasing: slower pursuers catch faster evaders among obstacles (seed 002, mpe2 ``simple_tag``).

Seed 002's chasing problem ("the fugitives are faster [...] The drones are set to a
slower speed and chase down the intelligent escapees. There will be obstacles in
them that will block their route") with mpe2's ``mpe2/simple_tag/simple_tag.py``
semantics: pursuers (mpe2's adversaries) have radius 0.075, accel 3.0 and max speed
1.0; evaders radius 0.05, accel 4.0, max speed 1.3; obstacles radius 0.2. The seed's
matches are presets (:data:`PRESETS`): 1 v 1, 3 v 1 and 5 v 3.

Agents ``0 .. P−1`` are the pursuers, ``P .. P+E−1`` the evaders. Every agent has the
same observation layout, so the arrays stay ``[B, N, O]``::

    [v_i (D), p_i (D), p_o − p_i for every obstacle (M·D),
     p_j − p_i for every other agent j in agent order ((N−1)·D),
     v_j for every other agent j in agent order ((N−1)·D),
     team flag (1: 1 for a pursuer, 0 for an evader)]

(mpe2 gives only the evaders' velocities; here every other agent's velocity is given.)

Reward (mpe2 ``adversary_reward`` / ``agent_reward``), with ``caught(p, e)`` the
overlap of pursuer ``p`` and evader ``e``::

    pursuer:  catch_reward · Σ_{p,e} caught(p, e)       (the same for the whole team)
    evader e: −catch_reward · Σ_p caught(p, e) − Σ_d bound(|p_e,d|)

with mpe2's optional shaping (``shaping=True``): pursuers ``−0.1 · Σ_p min_e ‖p_p − p_e‖``,
evader ``e`` ``+0.1 · Σ_p ‖p_e − p_p‖``.

Constraints (see :mod:`.constraints`): a catch is the pursuers' goal and the evaders'
loss, not a safety violation, so agents are constrained only against their
``n_constraint_agents`` nearest *team mates* (slots beyond a team's size are inactive,
``constraints.ABSENT_VALUE``), then the ``n_constraint_obstacles`` nearest obstacles.
Cost (:meth:`.Scenario.cost`): the number of team mates and obstacles the agent
overlaps, the ``collisions`` metric; catches are not in it, and the arena has no hard
boundary (mpe2's soft ``bound`` is a reward term). The reward has no collision term,
so there is no ``collision_penalty``.
Info: ``catches`` (pursuer: evaders it overlaps; evader: pursuers overlapping it),
``collisions`` (team mates and obstacles overlapped), ``distance`` (pursuer: to the
nearest evader; evader: to the nearest pursuer), ``success`` (pursuer: every evader
caught; evader: not caught).
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import Constraints, other_agents
from torchrl_safe_marl.envs.scenarios.constraints import pair_collisions
from torchrl_safe_marl.envs.scenarios.obstacle_field import ObstacleField
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.scenarios.rewards import boundary_penalty
from torchrl_safe_marl.envs.world import World

PRESETS: dict[str, dict[str, int]] = {
    "1v1": {"n_pursuers": 1, "n_evaders": 1},
    "3v1": {"n_pursuers": 3, "n_evaders": 1},
    "5v3": {"n_pursuers": 5, "n_evaders": 3},
}
PURSUER_COLOR = (0.85, 0.35, 0.35)  # mpe2 adversary
EVADER_COLOR = (0.35, 0.85, 0.35)  # mpe2 good agent
SHAPING = 0.1  # mpe2 simple_tag shaping weight


class Tag(ObstacleField):
    """Predator–prey among static obstacles.

    Args:
        n_pursuers: number of pursuers ``P`` (mpe2: 3).
        n_evaders: number of evaders ``E`` (mpe2: 1).
        n_obstacles: number of static obstacles ``M`` (mpe2: 2).
        obstacle_size: obstacle radius (mpe2: 0.2).
        pursuer_size, evader_size: radii (mpe2: 0.075, 0.05).
        pursuer_accel, evader_accel: control force per unit action (mpe2: 3.0, 4.0).
        pursuer_max_speed, evader_max_speed: speed limits (mpe2: 1.0, 1.3).
        catch_reward: reward of a catch to the pursuers, cost to the evader (mpe2: 10).
        shaping: add mpe2's distance shaping.
        n_constraint_agents: team mates each agent has a collision constraint for,
            default ``min(2, max(P, E) − 1)``.
        n_constraint_obstacles: obstacles each agent has a collision constraint for,
            default ``min(2, M)``.
        constraint_margin: clearance added to the sum of radii in the constraints.
        terminate_on_success: end the episode when every evader is caught at once
            (mpe2's ``terminate_on_success``).

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("tag", **PRESETS["3v1"])
        >>> scenario.groups()
        {'pursuers': slice(0, 3, None), 'evaders': slice(3, 4, None)}
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> scenario.observation(world).shape
        (2, 4, 21)
    """

    name = "tag"
    obstacle_color = (0.25, 0.25, 0.25)  # mpe2 landmark

    def __init__(
        self,
        n_pursuers: int = 3,
        n_evaders: int = 1,
        n_obstacles: int = 2,
        obstacle_size: float = 0.2,
        pursuer_size: float = 0.075,
        evader_size: float = 0.05,
        pursuer_accel: float = 3.0,
        evader_accel: float = 4.0,
        pursuer_max_speed: float = 1.0,
        evader_max_speed: float = 1.3,
        catch_reward: float = 10.0,
        shaping: bool = False,
        n_constraint_agents: int | None = None,
        n_constraint_obstacles: int | None = None,
        constraint_margin: float = 0.0,
        terminate_on_success: bool = False,
    ) -> None:
        if int(n_pursuers) < 1 or int(n_evaders) < 1:
            raise ValueError(
                f"tag needs at least one pursuer and one evader, got {n_pursuers}, {n_evaders}"
            )
        super().__init__(int(n_pursuers) + int(n_evaders))
        self._init_obstacles(n_obstacles, obstacle_size)
        self.n_pursuers, self.n_evaders = int(n_pursuers), int(n_evaders)
        self.is_pursuer = np.arange(self.n_agents) < self.n_pursuers  # [N]
        self.agent_size = np.where(self.is_pursuer, pursuer_size, evader_size)  # [N]
        self.agent_accel = np.where(self.is_pursuer, pursuer_accel, evader_accel)  # [N]
        self.agent_max_speed = np.where(self.is_pursuer, pursuer_max_speed, evader_max_speed)
        self.catch_reward = float(catch_reward)
        self.shaping = shaping
        largest_team = max(self.n_pursuers, self.n_evaders)
        self._init_neighbour_constraints(
            n_constraint_agents,
            n_constraint_obstacles,
            constraint_margin,
            agent_partners=largest_team - 1,
        )
        self.terminate_on_success = terminate_on_success
        self._team_mates = self.is_pursuer[:, None] == self.is_pursuer[None, :]  # [N, N]
        self._others = other_agents(self.n_agents)  # [N, N-1]

    def groups(self) -> dict[str, slice]:
        return {
            "pursuers": slice(0, self.n_pursuers),
            "evaders": slice(self.n_pursuers, self.n_agents),
        }

    @property
    def pursuers(self) -> slice:
        return self.groups()["pursuers"]

    @property
    def evaders(self) -> slice:
        return self.groups()["evaders"]

    def make_world(self, num_envs: int) -> World:
        spec = self.entity_spec(self.agent_size, agent_max_speed=self.agent_max_speed)
        return World(num_envs=num_envs, n_agents=self.n_agents, entities=spec, dim_p=self.dim_p)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        num_reset, largest = len(env_ids), float(self.agent_size.max())
        # mpe2: agents uniform in [-1, 1], obstacles in [-0.9, 0.9]; here also kept apart.
        agents = place_apart(rng, num_reset, self.n_agents, -1.0, 1.0, world.dim_p, 2 * largest)
        obstacles = self.place_obstacles(rng, -0.9, 0.9, largest, avoid=agents)
        world.pos[env_ids] = np.concatenate([agents, obstacles], axis=1)
        world.vel[env_ids] = 0.0

    # ---- dynamics ------------------------------------------------------------------
    def action_force(self, world: World, action: np.ndarray) -> np.ndarray:
        return self.agent_accel[None, :, None] * action  # mpe2 per-agent sensitivity

    def force_gain(self, world: World) -> np.ndarray:
        return self.agent_accel  # [N]

    # ---- per-step quantities -------------------------------------------------------------
    def caught(self, world: World) -> np.ndarray:
        """Whether pursuer ``p`` overlaps evader ``e``, ``[B, P, E]``."""
        return world.memo("caught", lambda: pair_collisions(world, self.pursuers, self.evaders))

    def catches(self, world: World) -> np.ndarray:
        """Evaders a pursuer overlaps, pursuers an evader is overlapped by, ``[B, N]``."""
        caught = self.caught(world)
        return np.concatenate([caught.sum(axis=2), caught.sum(axis=1)], axis=1)

    def chase_distances(self, world: World) -> np.ndarray:
        """Distance of every pursuer to every evader, ``[B, P, E]``."""
        return world.memo("chase_distances", lambda: world.distances(self.pursuers, self.evaders))

    def collisions(self, world: World) -> np.ndarray:
        """Team mates and obstacles each agent overlaps, ``[B, N]``."""

        def compute() -> np.ndarray:
            agents = slice(0, self.n_agents)
            mates = (pair_collisions(world, agents, agents) & self._team_mates).sum(axis=-1)
            return mates + self.obstacle_collisions(world)

        return world.memo("collisions", compute)

    def observation(self, world: World) -> np.ndarray:
        pos, vel = world.agent_pos, world.agent_vel  # [B, N, D]
        num_envs, n_agents = world.num_envs, self.n_agents
        obstacle_rel = world.pos[:, None, self.obstacle_idx, :] - pos[:, :, None, :]  # [B, N, M, D]
        other_rel = pos[:, self._others, :] - pos[:, :, None, :]  # [B, N, N-1, D]
        other_vel = vel[:, self._others, :]  # [B, N, N-1, D]
        team = np.broadcast_to(self.is_pursuer[None, :, None], (num_envs, n_agents, 1))
        parts = [
            vel,
            pos,
            obstacle_rel.reshape(num_envs, n_agents, -1),
            other_rel.reshape(num_envs, n_agents, -1),
            other_vel.reshape(num_envs, n_agents, -1),
            team.astype(np.float64),
        ]
        return np.concatenate(parts, axis=-1)

    def reward(self, world: World) -> np.ndarray:
        caught = self.caught(world).astype(np.float64)  # [B, P, E]
        pursuer = np.repeat(
            self.catch_reward * caught.sum(axis=(1, 2))[:, None], self.n_pursuers, 1
        )
        evader = -self.catch_reward * caught.sum(axis=1)  # [B, E]
        evader = evader - boundary_penalty(world.pos[:, self.evaders])
        if self.shaping:
            chase = self.chase_distances(world)  # [B, P, E]
            pursuer = pursuer - SHAPING * chase.min(axis=2).sum(axis=1, keepdims=True)
            evader = evader + SHAPING * chase.sum(axis=1)
        return np.concatenate([pursuer, evader], axis=1)

    def constraints(self, world: World) -> Constraints:
        return self.neighbour_constraints(
            world, self.force_gain(world), agent_pairs=self._team_mates
        )

    def all_caught(self, world: World) -> np.ndarray:
        """Whether every evader is overlapped by a pursuer, ``[B]``."""
        return self.caught(world).any(axis=1).all(axis=1)

    def info(self, world: World) -> dict[str, np.ndarray]:
        chase = self.chase_distances(world)  # [B, P, E]
        caught_evader = self.caught(world).any(axis=1)  # [B, E]
        pursuer_success = np.repeat(self.all_caught(world)[:, None], self.n_pursuers, axis=1)
        return {
            "catches": self.catches(world).astype(np.float64),
            "collisions": self.collisions(world).astype(np.float64),
            "distance": np.concatenate([chase.min(axis=2), chase.min(axis=1)], axis=1),
            "success": np.concatenate([pursuer_success, ~caught_evader], axis=1).astype(np.float64),
        }

    def terminated(self, world: World) -> np.ndarray:
        if self.terminate_on_success:
            return self.all_caught(world)
        return super().terminated(world)

    def entity_colors(self, world: World) -> np.ndarray:
        colors = super().entity_colors(world)
        colors[self.pursuers] = PURSUER_COLOR
        colors[self.evaders] = EVADER_COLOR
        return colors

    def extra_repr(self) -> str:
        return (
            f"n_pursuers={self.n_pursuers}, n_evaders={self.n_evaders}, "
            f"n_obstacles={self.n_obstacles}"
        )
