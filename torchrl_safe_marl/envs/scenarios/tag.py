"""Chasing: mpe2's ``simple_tag_v4`` on the batched world (seed 002's chasing problem).

Seed 002's chasing problem ("the fugitives are faster [...] The drones are set to a
slower speed and chase down the intelligent escapees. There will be obstacles in
them that will block their route") is mpe2's ``mpe2/simple_tag/simple_tag.py``, and at
mpe2's settings (3 pursuers, 1 evader, 2 obstacles) it equals it step for step
(observations, rewards, contacts). The pursuers are mpe2's adversaries: radius 0.075,
accel 3.0, max speed 1.0, group ``"adversary"`` (PettingZoo names ``adversary_0``, …);
the evaders its good agents: radius 0.05, accel 4.0, max speed 1.3, group ``"agent"``
(``agent_0``, …); obstacles radius 0.2. The seed's matches are presets
(:data:`PRESETS`): 1 v 1, 3 v 1 and 5 v 3. Teams, catches, constraints, cost and
metrics: :mod:`.chase`.

Observation, ``observation_layout="mpe"`` (mpe2's; the two groups' sizes differ)::

    pursuer p: [v_p (D), p_p (D), p_o − p_p for every obstacle (M·D),
                p_j − p_p for every other agent j in agent order ((N−1)·D),
                v_e for every evader e (E·D)]
    evader e:  [v_e, p_e, obstacles (M·D), other agents ((N−1)·D),
                v_f for every other evader f ((E−1)·D)]

``observation_layout="common"`` gives every agent one layout, so that one group may
hold both teams (``group_map="all_in_one"``)::

    [v_i (D), p_i (D), p_o − p_i for every obstacle (M·D),
     p_j − p_i for every other agent j in agent order ((N−1)·D),
     v_j for every other agent j in agent order ((N−1)·D),
     team flag (1: 1 for a pursuer, 0 for an evader)]

Reward (mpe2 ``adversary_reward`` / ``agent_reward``), with ``caught(p, e)`` the
overlap of pursuer ``p`` and evader ``e``::

    pursuer:  catch_reward · Σ_{p,e} caught(p, e)       (the same for the whole team)
    evader e: −catch_reward · Σ_p caught(p, e) − Σ_d bound(|p_e,d|)

with mpe2's shaping, off in mpe2 (``shaping=True``): pursuers
``−0.1 · Σ_p min_e ‖p_p − p_e‖``, evader ``e`` ``+0.1 · Σ_p ‖p_e − p_p‖``. The
arena has no hard boundary (``bound`` is a reward term) and the reward no collision
term, so there is no ``collision_penalty``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import (
    Constraints,
    Scenario,
    other_agents,
    part_attribute,
)
from torchrl_safe_marl.envs.scenarios.chase import ADVERSARY, GOOD, Chase
from torchrl_safe_marl.envs.scenarios.obstacle_field import ObstacleField
from torchrl_safe_marl.envs.scenarios.rewards import boundary_penalty
from torchrl_safe_marl.envs.world import World

PRESETS: dict[str, dict[str, int]] = {
    "1v1": {"n_pursuers": 1, "n_evaders": 1},
    "3v1": {"n_pursuers": 3, "n_evaders": 1},
    "5v3": {"n_pursuers": 5, "n_evaders": 3},
}
SHAPING = 0.1  # mpe2 simple_tag shaping weight
ObservationLayout = Literal["mpe", "common"]
OBSERVATION_LAYOUTS = ("mpe", "common")


class Tag(Scenario):
    """Predator–prey among static obstacles: a :class:`.Chase`, an
    :class:`.ObstacleField` and :class:`.CollisionConstraints`, the parts it holds.

    Args:
        n_pursuers: number of pursuers ``P`` (mpe2's ``num_adversaries``: 3).
        n_evaders: number of evaders ``E`` (mpe2's ``num_good``: 1).
        n_obstacles: number of static obstacles ``M`` (mpe2: 2).
        obstacle_size: obstacle radius (mpe2: 0.2).
        pursuer_size, evader_size: radii (mpe2: 0.075, 0.05).
        pursuer_accel, evader_accel: control force per unit action (mpe2: 3.0, 4.0).
        pursuer_max_speed, evader_max_speed: speed limits (mpe2: 1.0, 1.3).
        catch_reward: reward of a catch to the pursuers, cost to the evader (mpe2: 10).
        shaping: add mpe2's distance shaping (off in mpe2).
        observation_layout: ``"mpe"``, mpe2's observation of each group; ``"common"``,
            one layout for every agent (for ``group_map="all_in_one"``).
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
        {'adversary': slice(0, 3, None), 'agent': slice(3, 4, None)}
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> {group: obs.shape for group, obs in scenario.observation(world).items()}
        {'adversary': (2, 3, 16), 'agent': (2, 1, 14)}
        >>> common = make_scenario("tag", observation_layout="common")
        >>> common.observation(world).shape
        (2, 4, 21)
    """

    name = "tag"
    n_adversaries = part_attribute("teams", "n_adversaries")
    n_good = part_attribute("teams", "n_good")
    adversaries = part_attribute("teams", "adversaries")
    good_agents = part_attribute("teams", "good_agents")
    is_adversary = part_attribute("teams", "is_adversary")
    agent_size = part_attribute("chase", "agent_size")
    agent_max_speed = part_attribute("chase", "agent_max_speed")
    catch_reward = part_attribute("chase", "catch_reward")
    n_obstacles = part_attribute("obstacles", "n_obstacles")
    obstacle_idx = part_attribute("obstacles", "idx")
    n_constraint_agents = part_attribute("collision", "n_constraint_agents")
    n_constraint_obstacles = part_attribute("collision", "n_constraint_obstacles")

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
        observation_layout: ObservationLayout = "mpe",
        n_constraint_agents: int | None = None,
        n_constraint_obstacles: int | None = None,
        constraint_margin: float = 0.0,
        terminate_on_success: bool = False,
    ) -> None:
        if observation_layout not in OBSERVATION_LAYOUTS:
            raise ValueError(
                f"unknown observation_layout {observation_layout!r}; known: {OBSERVATION_LAYOUTS}"
            )
        self.chase = Chase(
            self.name,
            n_pursuers,
            n_evaders,
            size=(pursuer_size, evader_size),
            accel=(pursuer_accel, evader_accel),
            max_speed=(pursuer_max_speed, evader_max_speed),
            catch_reward=catch_reward,
            terminate_on_success=terminate_on_success,
        )
        self.teams = self.chase.teams
        super().__init__(self.teams.n_agents)
        self.obstacles = ObstacleField(
            n_obstacles, obstacle_size, first=self.n_agents, color=(0.25, 0.25, 0.25)
        )  # mpe2 landmark colour
        self.collision = self.chase.collision_constraints(
            n_constraint_agents, n_constraint_obstacles, constraint_margin, self.n_obstacles
        )
        self.shaping = shaping
        self.observation_layout = observation_layout
        self._others = other_agents(self.n_agents)  # [N, N-1]
        # the evaders whose velocity each agent observes in mpe2's layout: every evader
        # for a pursuer, the other evaders for an evader
        evaders = np.arange(self.n_adversaries, self.n_agents)
        self._observed_evaders = {
            ADVERSARY: np.tile(evaders, (self.n_adversaries, 1)),  # [P, E]
            GOOD: evaders[other_agents(self.n_good)],  # [E, E-1]
        }

    def groups(self) -> dict[str, slice]:
        return {ADVERSARY: self.adversaries, GOOD: self.good_agents}

    def make_world(self, num_envs: int) -> World:
        spec = self.obstacles.entity_spec(
            self.n_agents, self.agent_size, agent_max_speed=self.agent_max_speed
        )
        return World(num_envs=num_envs, n_agents=self.n_agents, entities=spec, dim_p=self.dim_p)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        self.chase.place_agents(world, env_ids, rng, self.obstacles)

    # ---- dynamics ------------------------------------------------------------------
    def action_force(self, world: World, action: np.ndarray) -> np.ndarray:
        return self.chase.action_force(action)

    def force_gain(self, world: World) -> np.ndarray:
        return self.chase.agent_accel  # [N]

    # ---- per-step outputs ------------------------------------------------------------
    def chase_distances(self, world: World) -> np.ndarray:
        """Distance of every pursuer to every evader, ``[B, P, E]``."""
        return self.chase.chase_distances(world)

    def collisions(self, world: World) -> np.ndarray:
        return self.chase.collisions(world, self.obstacles)

    def constraints(self, world: World) -> Constraints:
        return self.chase.constraints(world, self.collision, self.obstacles)

    def info(self, world: World) -> dict[str, np.ndarray]:
        return self.chase.info(world, self.obstacles)

    def terminated(self, world: World) -> np.ndarray:
        return self.chase.terminated(world)

    def entity_colors(self, world: World) -> np.ndarray:
        return self.chase.paint(self.obstacles.paint(super().entity_colors(world)))

    def observation(self, world: World) -> np.ndarray | dict[str, np.ndarray]:
        pos, vel = world.agent_pos, world.agent_vel  # [B, N, D]
        num_envs, n_agents = world.num_envs, self.n_agents
        obstacle_rel = world.pos[:, None, self.obstacle_idx, :] - pos[:, :, None, :]  # [B, N, M, D]
        other_rel = pos[:, self._others, :] - pos[:, :, None, :]  # [B, N, N-1, D]
        shared = [vel, pos, obstacle_rel.reshape(num_envs, n_agents, -1)]
        shared.append(other_rel.reshape(num_envs, n_agents, -1))
        if self.observation_layout == "common":
            other_vel = vel[:, self._others, :].reshape(num_envs, n_agents, -1)
            team = np.broadcast_to(self.is_adversary[None, :, None], (num_envs, n_agents, 1))
            return np.concatenate([*shared, other_vel, team], axis=-1, dtype=np.float32)
        observations = {}
        for group, agents in self.groups().items():
            evader_vel = vel[:, self._observed_evaders[group], :]  # [B, n_g, k, D]
            parts = [part[:, agents] for part in shared]
            parts.append(evader_vel.reshape(num_envs, evader_vel.shape[1], -1))
            observations[group] = np.concatenate(parts, axis=-1, dtype=np.float32)
        return observations

    def reward(self, world: World) -> np.ndarray:
        team_catches, caught_by = self.chase.catch_counts(world)  # [B], [B, E]
        pursuer = np.repeat(self.catch_reward * team_catches[:, None], self.n_adversaries, 1)
        evader = -self.catch_reward * caught_by - boundary_penalty(world.pos[:, self.good_agents])
        if self.shaping:
            chase = self.chase_distances(world)  # [B, P, E]
            pursuer = pursuer - SHAPING * chase.min(axis=2).sum(axis=1, keepdims=True)
            evader = evader + SHAPING * chase.sum(axis=1)
        return np.concatenate([pursuer, evader], axis=1)

    def extra_repr(self) -> str:
        return (
            f"n_pursuers={self.n_adversaries}, n_evaders={self.n_good}, "
            f"n_obstacles={self.n_obstacles}, observation_layout={self.observation_layout!r}"
        )
