"""Cooperative communication: mpe2's ``simple_speaker_listener_v4`` on the batched world.

A speaker that cannot move sees which of three landmarks is the goal and says
``dim_c = 3`` values; a listener that cannot speak hears them and must reach the goal
(mpe2 ``mpe2/simple_speaker_listener/simple_speaker_listener.py``). Agent 0 is the
speaker (group ``"speaker"``), agent 1 the listener (``"listener"``), both of radius
0.075; the landmarks have radius 0.04, and nothing collides. Observations, as mpe2's::

    speaker:  [colour of the goal landmark (3)]
    listener: [v (D), p_l − p for every landmark (3·D), what the speaker said (3)]

Actions (:mod:`~torchrl_safe_marl.envs.action_layout`): the speaker's are its three
communication values in ``[0, 1]``, in either format; the listener's its movement
(``"force"``: ``[-1, 1]^2``; ``"mpe"``: mpe2's 5-dim vector).
Reward, the same for both: ``−‖p_listener − p_goal‖²``.
Cost: 0 (nothing collides), and there are no constraints (``K = 0``).
Info: ``distance`` (listener to goal, for both agents), ``collisions`` (0),
``success`` (the listener overlaps the goal landmark), ``centre_distance`` (from the
landmarks' centroid to the goal: where a listener that ignores the speaker and goes
to the middle of the landmarks ends, the behaviour seed 002 reports).
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import (
    Constraints,
    GroupActions,
    Scenario,
    every_agent,
)
from torchrl_safe_marl.envs.world import EntitySpec, World

N_LANDMARKS = 3
AGENT_SIZE = 0.075  # mpe2 speaker and listener
LANDMARK_SIZE = 0.04  # mpe2 landmarks
LANDMARK_COLORS = np.array([[0.65, 0.15, 0.15], [0.15, 0.65, 0.15], [0.15, 0.15, 0.65]])
AGENT_COLOR = (0.25, 0.25, 0.25)
SPEAKER, LISTENER = 0, 1


class SpeakerListener(Scenario):
    """A static speaker guides a silent listener to the goal landmark.

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("speaker_listener")
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> {group: obs.shape for group, obs in scenario.observation(world).items()}
        {'speaker': (2, 1, 3), 'listener': (2, 1, 11)}
    """

    name = "speaker_listener"
    dim_c = 3

    def __init__(self) -> None:
        super().__init__(n_agents=2)
        self.goal = np.zeros(0, dtype=np.int64)  # [B] index of each world's goal landmark

    def groups(self) -> dict[str, slice]:
        return {"speaker": slice(SPEAKER, SPEAKER + 1), "listener": slice(LISTENER, LISTENER + 1)}

    def group_actions(self) -> dict[str, GroupActions]:
        return {
            "speaker": GroupActions(moves=False, speaks=True),
            "listener": GroupActions(moves=True, speaks=False),
        }

    def make_world(self, num_envs: int) -> World:
        sizes = np.r_[np.full(self.n_agents, AGENT_SIZE), np.full(N_LANDMARKS, LANDMARK_SIZE)]
        movable = np.arange(len(sizes)) == LISTENER
        spec = EntitySpec.build(sizes, movable=movable, collide=np.zeros(len(sizes), dtype=bool))
        self.goal = np.zeros(num_envs, dtype=np.int64)
        return World(num_envs, self.n_agents, spec, dim_p=self.dim_p, dim_c=self.dim_c)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        self.goal[env_ids] = rng.integers(N_LANDMARKS, size=len(env_ids))
        world.pos[env_ids] = rng.uniform(-1.0, 1.0, (len(env_ids), world.n_entities, world.dim_p))
        world.vel[env_ids] = 0.0

    # ---- per-step quantities -------------------------------------------------------------
    def goal_position(self, world: World) -> np.ndarray:
        """Position of each world's goal landmark, ``[B, D]``."""
        return world.pos[np.arange(world.num_envs), self.n_agents + self.goal]

    def goal_distance(self, world: World) -> np.ndarray:
        """Distance of the listener to the goal, ``[B]``."""
        return world.memo(
            "goal_distance",
            lambda: np.linalg.norm(world.pos[:, LISTENER] - self.goal_position(world), axis=-1),
        )

    def observation(self, world: World) -> dict[str, np.ndarray]:
        landmarks = world.pos[:, self.n_agents :]  # [B, L, D]
        listener_pos = world.pos[:, LISTENER]  # [B, D]
        listener = np.concatenate(
            [
                world.vel[:, LISTENER],
                (landmarks - listener_pos[:, None]).reshape(world.num_envs, -1),
                world.comm[:, SPEAKER],
            ],
            axis=-1,
            dtype=np.float32,
        )
        speaker = LANDMARK_COLORS[self.goal].astype(np.float32)
        return {"speaker": speaker[:, None], "listener": listener[:, None]}

    def reward(self, world: World) -> np.ndarray:
        offset = world.pos[:, LISTENER] - self.goal_position(world)
        reward = -np.sum(np.square(offset), axis=-1)  # [B], mpe2's squared distance
        return np.repeat(reward[:, None], self.n_agents, axis=1)

    def constraints(self, world: World) -> Constraints:
        shape = (world.num_envs, self.n_agents, 0)
        return Constraints(
            np.zeros(shape), np.zeros((*shape, self.action_dim)), np.zeros(shape, dtype=np.int64)
        )

    def collisions(self, world: World) -> np.ndarray:
        return np.zeros((world.num_envs, self.n_agents), dtype=np.int64)

    def info(self, world: World) -> dict[str, np.ndarray]:
        shape = (world.num_envs, self.n_agents)
        distance = self.goal_distance(world)
        centre = world.pos[:, self.n_agents :].mean(axis=1)  # [B, D]
        centre_distance = np.linalg.norm(centre - self.goal_position(world), axis=-1)
        success = distance < AGENT_SIZE + LANDMARK_SIZE
        return {
            "collisions": np.zeros(shape),
            "distance": every_agent(distance, self.n_agents),
            "success": every_agent(success, self.n_agents),
            "centre_distance": every_agent(centre_distance, self.n_agents),
        }

    def entity_colors(self, world: World) -> np.ndarray:
        colors = np.tile(np.asarray(AGENT_COLOR), (world.n_entities, 1))
        colors[self.n_agents :] = LANDMARK_COLORS
        if len(self.goal):  # the listener in its goal's colour, lighter (world 0)
            colors[LISTENER] = np.minimum(LANDMARK_COLORS[self.goal[0]] + 0.45, 1.0)
        return colors

    def extra_repr(self) -> str:
        return "speaker, listener"
