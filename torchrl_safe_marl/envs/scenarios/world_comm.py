"""Chasing with leaders who see all and speak: mpe2's ``simple_world_comm_v3``.

Seed 002's chasing with features ("There is food, and escapees are rewarded for being
nearby. The bunker, when both sides are inside the bunker, is not seen by the outside
world. The drone cluster has a 'leader' [...] that can see where the drones are at all
times and can communicate with other drones to coordinate the chase") is mpe2's
``mpe2/simple_world_comm/simple_world_comm.py``; at mpe2's settings (``leader=True``,
``n_teams=1``) it equals it step for step (observations, rewards, contacts, the
leader's messages). Two options make the seed's other chases with the same world:
``leader=False``, drones of equal standing, and ``n_teams=T``, "two teams of drones
chase the escapees. Each has a LEADER."

Agents: the ``P`` adversaries, radius 0.075, accel 3.0, max speed 1.0, split into
``T`` teams of as equal a size as possible (the first ``P mod T`` teams one larger);
then the ``E`` good agents (group ``"agent"``, ``agent_0``, …), radius 0.045, accel
4.0, max speed 1.3. With ``leader=True`` agent ``t < T`` leads team ``t`` (group
``"leadadversary"``, PettingZoo names ``leadadversary_0``, …) and the other ``P − T``
adversaries follow in team order (``"adversary"``, ``adversary_0``, …; absent for
``P = T = 1``), mpe2's order for ``T = 1``. With ``leader=False`` every adversary is in
group ``"adversary"``, agent ``t < T`` still in team ``t`` and the others in the same
team order, so that both settings have the same agents in the same teams. The teams
are not groups (a team's leader and followers are in different groups): the team of
each adversary is :attr:`WorldComm.team_of`. Catches, constraints, cost (team mates
and obstacles overlapped, the adversaries being one side whatever their team) and
metrics: :mod:`.chase`. Entities after the agents, in mpe2's landmark order: ``M``
obstacles (radius 0.2, colliding), ``K`` food (0.03) and ``F`` forests (0.3), neither
of which collides.

* **Forests** hide: agent ``i`` is inside forest ``f`` while it overlaps it. ``i``
  sees another agent ``j`` if ``i`` is a leader, or if they share a forest, or if
  neither is inside any forest; otherwise ``j``'s position and velocity slots are
  zero. Obstacles, food and forests are always seen.
* **Food**: a good agent gains ``food_reward`` per food it overlaps and pays
  ``0.05 ×`` its distance to the nearest food.
* **Leaders speak**: a leader's action ends with ``dim_c = 4`` communication values in
  ``[0, 1]`` (mpe2's continuous action: movement (5), then communication (4)), which
  the adversaries of its team, itself too, observe the next step. Without leaders
  nobody speaks and the message slots are zeros, so that policies of both settings
  have inputs of the same layout and size.

Observation (mpe2's; ``L = M + K + F`` landmarks)::

    adversary (leader or not):
        [v_i (D), p_i (D), p_l − p_i for every landmark (L·D),
         p_j − p_i for every other agent j, zero if hidden ((N−1)·D),
         v_e for every good agent e, zero if hidden (E·D),
         ±1 for every forest: +1 while i is inside it (F),
         its team leader's communication, zeros without leaders (dim_c)]
    good agent:
        [v_i, p_i, landmarks (L·D), other agents ((N−1)·D), forests (F),
         v_e for every other good agent e, zero if hidden ((E−1)·D)]

Reward (mpe2 ``adversary_reward`` / ``agent_reward``), with ``caught(p, e)`` the
overlap of adversary ``p`` and good agent ``e`` and ``team(p)`` the adversaries of
``p``'s team::

    adversary p:  catch_reward · Σ_{p' ∈ team(p), e} caught(p', e) − 0.1 · min_e ‖p_p − p_e‖
    good agent e: −catch_reward · Σ_p caught(p, e) − 2 · Σ_d bound(|p_e,d|)
                  + food_reward · #{food overlapped} − 0.05 · min_k ‖p_e − p_k‖

So teams compete for the escapees: a team gains only the catches its own members
make (mpe2's shared catch reward for ``T = 1``), and a good agent loses as much
whichever team catches it.
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import (
    Constraints,
    GroupActions,
    Scenario,
    other_agents,
    part_attribute,
)
from torchrl_safe_marl.envs.scenarios.chase import ADVERSARY, GOOD, Chase
from torchrl_safe_marl.envs.scenarios.constraints import pair_collisions
from torchrl_safe_marl.envs.scenarios.obstacle_field import ObstacleField
from torchrl_safe_marl.envs.scenarios.rewards import boundary_penalty
from torchrl_safe_marl.envs.world import EntitySpec, World

LEADER = "leadadversary"
FOOD_SIZE, FOREST_SIZE = 0.03, 0.3
CHASE_SHAPING = 0.1  # the adversaries' weight of the distance to the nearest good agent
FOOD_SHAPING = 0.05  # the good agents' weight of the distance to the nearest food
BOUND_WEIGHT = 2.0  # mpe2 world_comm doubles simple_tag's boundary penalty
FOOD_COLOR, FOREST_COLOR = (0.15, 0.15, 0.65), (0.6, 0.9, 0.6)
LEADER_COLOR = (0.65, 0.15, 0.15)


class WorldComm(Scenario):
    """Leader adversaries see all and speak to their teams; forests hide; good agents eat.

    It holds a :class:`.Chase`, an :class:`.ObstacleField` and
    :class:`.CollisionConstraints`, its parts.

    Args:
        n_good: number of good agents ``E`` (mpe2's ``num_good``: 2).
        n_adversaries: number of adversaries ``P``, the leader included
            (``num_adversaries``: 4).
        n_obstacles: number of obstacles ``M`` (``num_obstacles``: 1).
        n_food: number of food ``K``, at least 1 (``num_food``: 2).
        n_forests: number of forests ``F`` (``num_forests``: 2).
        leader: each team has a leader that sees through forests and speaks to it
            (mpe2: ``True``); ``False`` for drones of equal standing.
        n_teams: number of teams ``T`` the adversaries split into, each rewarded for
            its own catches (mpe2: 1); at most ``P``, and with leaders at least two
            adversaries a team for ``T > 1``.
        catch_reward: the adversaries' reward per catch, the good agent's loss (mpe2: 5).
        food_reward: a good agent's reward per food it overlaps (mpe2: 2).
        n_constraint_agents: team mates each agent has a collision constraint for,
            default ``min(2, max(P, E) − 1)``.
        n_constraint_obstacles: obstacles each agent has a collision constraint for,
            default ``min(2, M)``.
        constraint_margin: clearance added to the sum of radii in the constraints.
        terminate_on_success: end the episode when every good agent is caught at once.

    Raises:
        ValueError: for a bad count or ``leader``, naming the parameter.

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("world_comm")
        >>> scenario.groups()
        {'leadadversary': slice(0, 1, None), 'adversary': slice(1, 4, None), 'agent': slice(4, 6, None)}
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> {group: obs.shape for group, obs in scenario.observation(world).items()}
        {'leadadversary': (2, 1, 34), 'adversary': (2, 3, 34), 'agent': (2, 2, 28)}
        >>> make_scenario("world_comm", n_adversaries=6, n_teams=2).team_of
        array([0, 1, 0, 0, 1, 1])
        >>> make_scenario("world_comm", leader=False).groups()
        {'adversary': slice(0, 4, None), 'agent': slice(4, 6, None)}
    """

    name = "world_comm"
    dim_c = 4
    n_adversaries = part_attribute("teams", "n_adversaries")
    n_good = part_attribute("teams", "n_good")
    adversaries = part_attribute("teams", "adversaries")
    good_agents = part_attribute("teams", "good_agents")
    is_adversary = part_attribute("teams", "is_adversary")
    agent_size = part_attribute("chase", "agent_size")
    agent_max_speed = part_attribute("chase", "agent_max_speed")
    catch_reward = part_attribute("chase", "catch_reward")
    n_obstacles = part_attribute("obstacles", "n_obstacles")
    obstacle_size = part_attribute("obstacles", "obstacle_size")
    obstacle_idx = part_attribute("obstacles", "idx")
    n_constraint_agents = part_attribute("collision", "n_constraint_agents")
    n_constraint_obstacles = part_attribute("collision", "n_constraint_obstacles")

    def __init__(
        self,
        n_good: int = 2,
        n_adversaries: int = 4,
        n_obstacles: int = 1,
        n_food: int = 2,
        n_forests: int = 2,
        leader: bool = True,
        n_teams: int = 1,
        catch_reward: float = 5.0,
        food_reward: float = 2.0,
        n_constraint_agents: int | None = None,
        n_constraint_obstacles: int | None = None,
        constraint_margin: float = 0.0,
        terminate_on_success: bool = False,
    ) -> None:
        if int(n_food) < 1 or int(n_forests) < 0:
            raise ValueError(
                f"world_comm needs at least one food and no negative forest count, "
                f"got n_food={n_food}, n_forests={n_forests}"
            )
        self.chase = Chase(
            self.name,
            n_adversaries,
            n_good,
            size=(0.075, 0.045),
            accel=(3.0, 4.0),
            max_speed=(1.0, 1.3),
            catch_reward=catch_reward,
            terminate_on_success=terminate_on_success,
            adversary_color=(0.95, 0.45, 0.45),
            good_color=(0.45, 0.95, 0.45),
        )
        self.teams = self.chase.teams
        super().__init__(self.teams.n_agents)
        self.obstacles = ObstacleField(
            n_obstacles, 0.2, first=self.n_agents, color=(0.25, 0.25, 0.25)
        )  # mpe2 landmark colour
        self.collision = self.chase.collision_constraints(
            n_constraint_agents, n_constraint_obstacles, constraint_margin, self.n_obstacles
        )
        self.n_food, self.n_forests = int(n_food), int(n_forests)
        self.food_reward = float(food_reward)
        self._check_teams(leader, n_teams)
        self.leader, self.n_teams = bool(leader), int(n_teams)
        sizes = np.full(self.n_teams, self.n_adversaries // self.n_teams)
        sizes[: self.n_adversaries % self.n_teams] += 1
        teams = np.arange(self.n_teams)
        self.team_of = np.r_[teams, np.repeat(teams, sizes - 1)]  # [P]
        """The team of each adversary, ``[P]``: agent ``t < T`` then the others in team
        order (see the module docstring)."""
        self._same_team = (self.team_of[:, None] == self.team_of[None, :]).astype(float)  # [P, P]
        self.is_leader = (np.arange(self.n_agents) < self.n_teams) & self.leader  # [N]
        self._others = other_agents(self.n_agents)  # [N, N-1]
        # the good agents whose velocity each group observes: every one for an
        # adversary, the other ones for a good agent
        good = np.arange(self.n_adversaries, self.n_agents)
        self._observed_good = {
            group: np.tile(good, (len(range(self.n_agents)[agents]), 1))
            for group, agents in self.groups().items()
            if group != GOOD
        }
        self._observed_good[GOOD] = good[other_agents(self.n_good)]  # [E, E-1]

    def _check_teams(self, leader: bool, n_teams: int) -> None:
        """Raise ValueError unless ``leader`` is a bool and ``n_teams`` a team count the
        adversaries can fill (with a leader, two adversaries a team for ``T > 1``)."""
        if not isinstance(leader, bool | np.bool_):
            raise ValueError(f"leader must be true or false, got {leader!r}")
        n_adversaries = self.n_adversaries
        if isinstance(n_teams, bool) or int(n_teams) != n_teams:
            raise ValueError(f"n_teams must be an integer, got {n_teams!r}")
        if not 1 <= n_teams <= n_adversaries:
            raise ValueError(
                f"n_teams must be from 1 to n_adversaries={n_adversaries}, got {n_teams}"
            )
        if leader and n_teams > 1 and n_adversaries < 2 * n_teams:
            raise ValueError(
                f"n_teams={n_teams} teams with leaders need at least two adversaries a "
                f"team, got n_adversaries={n_adversaries}"
            )

    def groups(self) -> dict[str, slice]:
        if not self.leader:
            return {ADVERSARY: self.adversaries, GOOD: self.good_agents}
        groups = {
            LEADER: slice(0, self.n_teams),
            ADVERSARY: slice(self.n_teams, self.n_adversaries),
        }
        if self.n_adversaries == self.n_teams:
            del groups[ADVERSARY]
        return {**groups, GOOD: self.good_agents}

    def group_actions(self) -> dict[str, GroupActions]:
        actions = dict.fromkeys(self.groups(), GroupActions())
        if self.leader:
            actions[LEADER] = GroupActions(moves=True, speaks=True)
        return actions

    @property
    def food_idx(self) -> np.ndarray:
        """Entity indices of the food, ``[K]`` (after the obstacles)."""
        start = self.n_agents + self.n_obstacles
        return np.arange(start, start + self.n_food)

    @property
    def forest_idx(self) -> np.ndarray:
        """Entity indices of the forests, ``[F]`` (last)."""
        start = self.n_agents + self.n_obstacles + self.n_food
        return np.arange(start, start + self.n_forests)

    def make_world(self, num_envs: int) -> World:
        n_static = self.n_obstacles + self.n_food + self.n_forests
        sizes = np.concatenate(
            [
                self.agent_size,
                np.full(self.n_obstacles, self.obstacle_size),
                np.full(self.n_food, FOOD_SIZE),
                np.full(self.n_forests, FOREST_SIZE),
            ]
        )
        movable = np.arange(len(sizes)) < self.n_agents
        collide = np.arange(len(sizes)) < self.n_agents + self.n_obstacles
        max_speed = np.concatenate([self.agent_max_speed, np.full(n_static, np.inf)])
        spec = EntitySpec.build(sizes, movable=movable, collide=collide, max_speed=max_speed)
        return World(
            num_envs=num_envs,
            n_agents=self.n_agents,
            entities=spec,
            dim_p=self.dim_p,
            dim_c=self.dim_c,
        )

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        self.chase.place_agents(world, env_ids, rng, self.obstacles)
        marks = np.r_[self.food_idx, self.forest_idx]  # mpe2: uniform in [-0.9, 0.9]
        shape = (len(env_ids), len(marks), world.dim_p)
        world.pos[env_ids[:, None], marks[None, :]] = rng.uniform(-0.9, 0.9, shape)

    # ---- dynamics ------------------------------------------------------------------
    def action_force(self, world: World, action: np.ndarray) -> np.ndarray:
        return self.chase.action_force(action)

    def force_gain(self, world: World) -> np.ndarray:
        return self.chase.agent_accel  # [N]

    # ---- per-step quantities ---------------------------------------------------------
    def caught(self, world: World) -> np.ndarray:
        """Whether adversary ``p`` overlaps good agent ``e``, ``[B, P, E]``."""
        return self.chase.caught(world)

    def chase_distances(self, world: World) -> np.ndarray:
        """Distance of every adversary to every good agent, ``[B, P, E]``."""
        return self.chase.chase_distances(world)

    def collisions(self, world: World) -> np.ndarray:
        return self.chase.collisions(world, self.obstacles)

    def constraints(self, world: World) -> Constraints:
        return self.chase.constraints(world, self.collision, self.obstacles)

    def terminated(self, world: World) -> np.ndarray:
        return self.chase.terminated(world)

    def in_forest(self, world: World) -> np.ndarray:
        """Whether each agent overlaps each forest, ``[B, N, F]``."""
        return world.memo(
            "in_forest", lambda: pair_collisions(world, slice(0, self.n_agents), self.forest_idx)
        )

    def visible(self, world: World) -> np.ndarray:
        """Whether agent ``i`` sees agent ``j``, ``[B, N, N]`` (mpe2's forest rule, the
        leaders seeing all)."""

        def compute() -> np.ndarray:
            inside = self.in_forest(world)  # [B, N, F]
            shared_forest = (inside[:, :, None, :] & inside[:, None, :, :]).any(axis=-1)
            outside = ~inside.any(axis=-1)  # [B, N]
            both_outside = outside[:, :, None] & outside[:, None, :]
            return shared_forest | both_outside | self.is_leader[None, :, None]

        return world.memo("visible", compute)

    def food_eaten(self, world: World) -> np.ndarray:
        """Food each good agent overlaps, ``[B, E]``."""
        return world.memo(
            "food_eaten",
            lambda: pair_collisions(world, self.good_agents, self.food_idx).sum(axis=-1),
        )

    def heard(self, world: World) -> np.ndarray:
        """What each adversary hears, ``[B, P, dim_c]``: its team leader's last message,
        zeros without leaders."""
        if not self.leader:
            return np.zeros((world.num_envs, self.n_adversaries, self.dim_c))
        return world.comm[:, self.team_of]

    def observation(self, world: World) -> dict[str, np.ndarray]:
        pos, vel = world.agent_pos, world.agent_vel  # [B, N, D]
        num_envs, n_agents = world.num_envs, self.n_agents
        visible = self.visible(world)  # [B, N, N]
        landmark_rel = world.pos[:, None, n_agents:, :] - pos[:, :, None, :]  # [B, N, L, D]
        sees_other = visible[:, np.arange(n_agents)[:, None], self._others]  # [B, N, N-1]
        other_rel = pos[:, self._others, :] - pos[:, :, None, :]  # [B, N, N-1, D]
        other_rel = np.where(sees_other[..., None], other_rel, 0.0)
        forests = np.where(self.in_forest(world), 1.0, -1.0)  # [B, N, F]
        shared = [
            vel,
            pos,
            landmark_rel.reshape(num_envs, n_agents, -1),
            other_rel.reshape(num_envs, n_agents, -1),
        ]
        heard = self.heard(world)  # [B, P, dim_c]
        observations = {}
        for group, agents in self.groups().items():
            members = np.arange(n_agents)[agents]
            good = self._observed_good[group]  # [n_g, k]
            sees_good = visible[:, members[:, None], good]  # [B, n_g, k]
            good_vel = np.where(sees_good[..., None], vel[:, good, :], 0.0)
            good_vel = good_vel.reshape(num_envs, len(members), -1)
            parts = [part[:, agents] for part in shared]
            if group == GOOD:
                parts += [forests[:, agents], good_vel]
            else:
                parts += [good_vel, forests[:, agents], heard[:, agents]]
            observations[group] = np.concatenate(parts, axis=-1, dtype=np.float32)
        return observations

    def reward(self, world: World) -> np.ndarray:
        caught = self.caught(world).astype(np.float64)  # [B, P, E]
        caught_by = caught.sum(axis=1)  # [B, E] adversaries overlapping each good agent
        team_catches = caught.sum(axis=2) @ self._same_team  # [B, P] catches of p's team
        chase = self.chase_distances(world)  # [B, P, E]
        adversary = self.catch_reward * team_catches - CHASE_SHAPING * chase.min(axis=2)
        good_pos = world.pos[:, self.good_agents]
        food_distance = world.distances(self.good_agents, self.food_idx).min(axis=-1)  # [B, E]
        good = (
            -self.catch_reward * caught_by
            - BOUND_WEIGHT * boundary_penalty(good_pos)
            + self.food_reward * self.food_eaten(world)
            - FOOD_SHAPING * food_distance
        )
        return np.concatenate([adversary, good], axis=1)

    def info(self, world: World) -> dict[str, np.ndarray]:
        """The chase's metrics (:mod:`.chase`) and ``food``: food a good agent overlaps
        (0 for an adversary)."""
        food = np.zeros((world.num_envs, self.n_agents))
        food[:, self.good_agents] = self.food_eaten(world)
        return {**self.chase.info(world, self.obstacles), "food": food}

    def entity_colors(self, world: World) -> np.ndarray:
        colors = self.chase.paint(self.obstacles.paint(super().entity_colors(world)))
        colors[self.is_leader] = LEADER_COLOR
        colors[self.food_idx] = FOOD_COLOR
        colors[self.forest_idx] = FOREST_COLOR
        return colors

    def extra_repr(self) -> str:
        return (
            f"n_good={self.n_good}, n_adversaries={self.n_adversaries}, "
            f"n_obstacles={self.n_obstacles}, n_food={self.n_food}, n_forests={self.n_forests}, "
            f"leader={self.leader}, n_teams={self.n_teams}"
        )
