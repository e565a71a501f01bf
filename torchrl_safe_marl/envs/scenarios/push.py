"""Keep-away: mpe2's ``simple_push_v3``, seed 002's control problem.

``L`` landmarks, one of them each world's goal; ``N`` good agents (group ``"agent"``)
that know the goal and are rewarded for being near it, and ``M`` adversaries
(``"adversary"``, seed 002's drones) that must push them away from it without knowing
which landmark it is (mpe2 ``mpe2/simple_push/simple_push.py``). Agents
``0 .. M−1`` are the adversaries, ``M .. M+N−1`` the good agents; every agent has
radius 0.05 and collides with every other (the pushing is contact forces), landmarks
(radius 0.05) collide with nothing. Observations, as mpe2's::

    agent:     [v (D), p_goal − p (D), own colour (3), p_l − p for every landmark (L·D),
                landmark colours (L·3), p_j − p for every other agent j in agent order ((M+N−1)·D)]
    adversary: [v (D), p_l − p for every landmark (L·D), p_j − p for every other agent ((M+N−1)·D)]

Colours as mpe2's: landmark ``l`` is ``0.1`` with ``0.9`` in channel ``(l + 1) mod 3``, a
good agent ``0.25`` with ``0.75`` in its goal's channel (mpe2 has ``L = 2``; beyond
three landmarks the colours repeat, and the good agents still have the goal's offset).

With ``leader=True`` adversary 0 is seed 002's leader ("a leader for the unification
of information", group ``"leadadversary"``, mpe2 ``simple_world_comm``'s name): it
observes besides the adversary observation every other agent's velocity
(``(M+N−1)·D``, the good agents' motion being what gives the goal away) and speaks
``dim_c = 2`` values (mpe2 push's ``world.dim_c``), which the other adversaries
observe at the end of theirs. Like the other drones it does not know the goal: the
seed's drones must infer it from the good agents' moves, and a leader told the goal
would turn the game into speaker–listener.

Reward (mpe2 ``agent_reward`` / ``adversary_reward``), ``d_i = ‖p_i − p_goal‖``::

    agent i:      −d_i
    adversary i:  min_{good j} d_j − d_i

Constraints (see :mod:`.constraints`) and cost: contacts with the other team are the
game (the adversaries push), not a safety violation, as catches in ``tag``; agents
are constrained against their ``n_constraint_agents`` nearest *team mates*, and the
cost is the number of team mates an agent overlaps (the ``collisions`` metric). The
reward has no collision term, so there is no ``collision_penalty``.
Info: ``collisions`` (team mates overlapped), ``contacts`` (agents of the other team
overlapped: the pushes), ``distance`` (own distance to the goal), ``success`` (good
agent: it overlaps the goal landmark; adversary: no good agent does).
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import (
    Constraints,
    GroupActions,
    Scenario,
    Teams,
    entity_layout,
    other_agents,
    part_attribute,
)
from torchrl_safe_marl.envs.scenarios.constraints import pair_collisions
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints
from torchrl_safe_marl.envs.world import World

ADVERSARY_COLOR = (0.75, 0.25, 0.25)  # mpe2 simple_push


class Push(Scenario):
    """Good agents reach a goal only they know; adversaries push them off it.

    Its two teams are a :class:`.Teams` part, its constraints a
    :class:`.CollisionConstraints` part.

    Args:
        n_agents: number of good agents ``N`` (mpe2: 1); the world has ``M + N`` agents.
        n_adversaries: number of adversaries ``M`` (mpe2: 1).
        n_landmarks: number of landmarks ``L`` (mpe2: 2).
        leader: adversary 0 leads the others (see the module docstring); needs
            ``M ≥ 2``.
        agent_size: radius of every agent (mpe2: 0.05).
        landmark_size: landmark radius (mpe2: 0.05).
        n_constraint_agents: team mates each agent has a collision constraint for,
            default ``min(2, max(M, N) − 1)``.
        constraint_margin: clearance added to the sum of radii in the constraints.

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("push", n_adversaries=3, leader=True)
        >>> scenario.groups()
        {'leadadversary': slice(0, 1, None), 'adversary': slice(1, 3, None), 'agent': slice(3, 4, None)}
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> {group: obs.shape for group, obs in scenario.observation(world).items()}
        {'leadadversary': (2, 1, 18), 'adversary': (2, 2, 14), 'agent': (2, 1, 23)}
    """

    name = "push"
    dim_c = 2
    n_adversaries = part_attribute("teams", "n_adversaries")
    n_good = part_attribute("teams", "n_good")
    adversaries = part_attribute("teams", "adversaries")
    good_agents = part_attribute("teams", "good_agents")
    is_adversary = part_attribute("teams", "is_adversary")
    n_constraint_agents = part_attribute("collision", "n_constraint_agents")
    n_constraint_obstacles = part_attribute("collision", "n_constraint_obstacles")
    constraint_margin = part_attribute("collision", "constraint_margin")

    def __init__(
        self,
        n_agents: int = 1,
        n_adversaries: int = 1,
        n_landmarks: int = 2,
        leader: bool = False,
        agent_size: float = 0.05,
        landmark_size: float = 0.05,
        n_constraint_agents: int | None = None,
        constraint_margin: float = 0.0,
    ) -> None:
        if int(n_agents) < 1 or int(n_adversaries) < 1 or int(n_landmarks) < 1:
            raise ValueError(
                f"push needs at least one good agent, adversary and landmark, got "
                f"n_agents={n_agents}, n_adversaries={n_adversaries}, n_landmarks={n_landmarks}"
            )
        if leader and int(n_adversaries) < 2:
            raise ValueError(f"leader=True needs n_adversaries >= 2, got {n_adversaries}")
        self.teams = Teams(n_adversaries=int(n_adversaries), n_good=int(n_agents))
        super().__init__(self.teams.n_agents)
        self.n_landmarks = int(n_landmarks)
        self.leader = bool(leader)
        self.agent_size, self.landmark_size = float(agent_size), float(landmark_size)
        self.collision = CollisionConstraints(
            n_constraint_agents,
            None,
            constraint_margin,
            agent_partners=max(self.n_good, self.n_adversaries) - 1,
        )
        self._team_mates = self.teams.team_mates  # [N, N]
        self._others = other_agents(self.n_agents)  # [N, N-1], mpe2's order
        channels = (np.arange(self.n_landmarks) + 1) % 3
        self.landmark_colors = np.full((self.n_landmarks, 3), 0.1)
        self.landmark_colors[np.arange(self.n_landmarks), channels] += 0.8
        self.goal = np.zeros(0, dtype=np.int64)  # [B] index of each world's goal landmark

    def groups(self) -> dict[str, slice]:
        adversaries = {"adversary": slice(0, self.n_adversaries)}
        if self.leader:
            adversaries = {"leadadversary": slice(0, 1), "adversary": slice(1, self.n_adversaries)}
        return {**adversaries, "agent": slice(self.n_adversaries, self.n_agents)}

    def group_actions(self) -> dict[str, GroupActions]:
        actions = dict.fromkeys(self.groups(), GroupActions())
        if self.leader:
            actions["leadadversary"] = GroupActions(moves=True, speaks=True)
        return actions

    def make_world(self, num_envs: int) -> World:
        spec = entity_layout(
            self.n_agents, self.agent_size, n_marks=self.n_landmarks, mark_size=self.landmark_size
        )
        self.goal = np.zeros(num_envs, dtype=np.int64)
        return World(num_envs, self.n_agents, spec, dim_p=self.dim_p, dim_c=self.dim_c)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        self.goal[env_ids] = rng.integers(self.n_landmarks, size=len(env_ids))
        world.pos[env_ids] = rng.uniform(-1.0, 1.0, (len(env_ids), world.n_entities, world.dim_p))
        world.vel[env_ids] = 0.0

    # ---- per-step quantities -------------------------------------------------------------
    def goal_position(self, world: World) -> np.ndarray:
        """Position of each world's goal landmark, ``[B, D]``."""
        return world.pos[np.arange(world.num_envs), self.n_agents + self.goal]

    def goal_distances(self, world: World) -> np.ndarray:
        """Distance of every agent to the goal, ``[B, N]``."""

        def compute() -> np.ndarray:
            offset = world.agent_pos - self.goal_position(world)[:, None]
            return np.sqrt(np.sum(np.square(offset), axis=-1))

        return world.memo("goal_distances", compute)

    def overlaps(self, world: World) -> np.ndarray:
        """Whether agent ``i`` overlaps agent ``j``, ``[B, N, N]`` (no self-overlap)."""
        agents = slice(0, self.n_agents)
        return world.memo("overlaps", lambda: pair_collisions(world, agents, agents))

    def collisions(self, world: World) -> np.ndarray:
        """Team mates each agent overlaps, ``[B, N]``."""
        return (self.overlaps(world) & self._team_mates).sum(axis=-1)

    def contacts(self, world: World) -> np.ndarray:
        """Agents of the other team each agent overlaps, ``[B, N]``."""
        return (self.overlaps(world) & ~self._team_mates).sum(axis=-1)

    def goal_color(self) -> np.ndarray:
        """Each world's good-agent colour, ``[B, 3]`` (0.75 in its goal's channel)."""
        colors = np.full((len(self.goal), 3), 0.25)
        colors[np.arange(len(self.goal)), (self.goal + 1) % 3] += 0.5
        return colors

    def observation(self, world: World) -> dict[str, np.ndarray]:
        num_envs, n_agents = world.num_envs, self.n_agents
        pos, vel = world.agent_pos, world.agent_vel  # [B, N, D]
        landmarks = world.pos[:, n_agents:]  # [B, L, D]
        landmark_rel = (landmarks[:, None] - pos[:, :, None]).reshape(num_envs, n_agents, -1)
        other_rel = (pos[:, self._others] - pos[:, :, None]).reshape(num_envs, n_agents, -1)
        good = self.good_agents
        n_good = self.n_good
        goal_rel = self.goal_position(world)[:, None] - pos[:, good]  # [B, N_good, D]
        colors = np.broadcast_to(self.goal_color()[:, None], (num_envs, n_good, 3))
        landmark_colors = np.broadcast_to(
            self.landmark_colors.reshape(-1), (num_envs, n_good, 3 * self.n_landmarks)
        )
        parts = {
            "agent": [
                vel[:, good],
                goal_rel,
                colors,
                landmark_rel[:, good],
                landmark_colors,
                other_rel[:, good],
            ]
        }
        adversary = [vel, landmark_rel, other_rel]
        if not self.leader:
            parts["adversary"] = [part[:, self.adversaries] for part in adversary]
        else:
            followers = slice(1, self.n_adversaries)
            other_vel = vel[:, self._others[0]].reshape(num_envs, 1, -1)  # the leader's view
            heard = np.broadcast_to(
                world.comm[:, :1], (num_envs, self.n_adversaries - 1, self.dim_c)
            )
            parts["leadadversary"] = [*(part[:, :1] for part in adversary), other_vel]
            parts["adversary"] = [*(part[:, followers] for part in adversary), heard]
        return {
            group: np.concatenate(parts[group], axis=-1, dtype=np.float32)
            for group in self.groups()
        }

    def reward(self, world: World) -> np.ndarray:
        distance = self.goal_distances(world)  # [B, N]
        nearest_good = distance[:, self.good_agents].min(axis=1, keepdims=True)  # [B, 1]
        adversary = nearest_good - distance[:, self.adversaries]
        return np.concatenate([adversary, -distance[:, self.good_agents]], axis=1)

    def constraints(self, world: World) -> Constraints:
        return self.collision.constraints(
            world, self.force_gain(world), agent_pairs=self._team_mates
        )

    def info(self, world: World) -> dict[str, np.ndarray]:
        distance = self.goal_distances(world)
        on_goal = distance[:, self.good_agents] < self.agent_size + self.landmark_size
        kept_off = np.repeat(~on_goal.any(axis=1, keepdims=True), self.n_adversaries, axis=1)
        return {
            "collisions": self.collisions(world).astype(np.float64),
            "contacts": self.contacts(world).astype(np.float64),
            "distance": distance,
            "success": np.concatenate([kept_off, on_goal], axis=1).astype(np.float64),
        }

    def entity_colors(self, world: World) -> np.ndarray:
        colors = np.tile(np.array([0.25, 0.25, 0.25]), (world.n_entities, 1))
        colors[self.adversaries] = ADVERSARY_COLOR
        if len(self.goal):  # the good agents in their goal's colour (world 0)
            colors[self.good_agents] = self.goal_color()[0]
        colors[self.n_agents :] = self.landmark_colors
        return colors

    def extra_repr(self) -> str:
        return (
            f"n_agents={self.n_good}, n_adversaries={self.n_adversaries}, "
            f"n_landmarks={self.n_landmarks}, leader={self.leader}"
        )
