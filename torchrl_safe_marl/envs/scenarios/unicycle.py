"""Fixed-point control of unicycle robots (seed 001, §4: Robotarium GRITSBots).

``N`` robots (seed: 4) start at random places of a ``3.2 × 2`` arena centred on the
origin and drive to fixed targets on a circle of radius ``target_radius`` (seed:
0.25) around the centre; robot ``k`` goes to angle ``−π/2 + 2πk/N``, which for four
robots is the seed's square ``(0, −0.25), (0.25, 0), (0, 0.25), (−0.25, 0)``. "If
there are no collision in the episode [...] otherwise the episode ends immediately":
:meth:`Unicycle.terminated` is true once any robot overlaps a robot or an obstacle,
or leaves the arena. The seed's collision distance between centres is 0.13 (robot
diameter 0.11 plus a margin), hence the default radius 0.065; its episodes are 50
steps (``max_steps=50`` of the env).

Unicycle kinematics, seed eq. (8)–(10): ``ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω``, with
the action ``(a_v, a_ω) ∈ [−1, 1]²`` giving ``v = a_v · max_linear_speed`` and
``ω = a_ω · max_angular_speed``. The heading ``θ`` ``[B, N]`` is scenario state (one
instance drives one world). Each step first turns, ``θ ← θ + ω·dt``, then the
particle world is given the force that makes its velocity ``u`` the commanded one
under mpe2's update ``u ← (1 − damping)·u + F·dt/m``::

    F = m · (v·(cos θ, sin θ) − (1 − damping)·u) / dt   ⇒   u' = v·(cos θ, sin θ).

As for every mpe2 particle, the position moves with the velocity of the previous
step (mpe2 integrates position first), and contact forces still act. The force is
not linear in the action (``force_jacobian`` is ``None``).

Observation of robot ``i`` (Cartesian in place of the seed's distance/angle pairs)::

    [cos θ_i, sin θ_i, u_i (2), p_i (2), g_i − p_i (2),
     p_j − p_i for every other robot j in agent order (2·(N−1)),
     p_o − p_i for every obstacle (2·M)]

Reward: the seed's goal term ``1000·(π/2 − |a_action|)`` rewards moving in the
direction of the target; with a commanded speed its analogue is the speed towards
the target, and the seed's collision cost −5000 becomes ``collision_penalty`` (5 by
the same ratio)::

    r_i = u_i · (g_i − p_i)/‖g_i − p_i‖ / max_linear_speed
          − collision_penalty · [i overlaps a robot or obstacle, or is out of the arena]

(``collision_penalty = 0``: crashes only in the cost and the termination).

Cost (:meth:`.Scenario.cost`): the number of robots and obstacles the robot overlaps
(the ``collisions`` metric), plus 1 while it reaches past an arena wall (the
``out_of_bounds`` metric).

Constraints (see :mod:`.constraints`): the ``n_constraint_agents`` nearest other
robots, the ``n_constraint_obstacles`` nearest obstacles and the 4 arena walls.
Info: ``collisions`` (robots and obstacles overlapped), ``out_of_bounds``,
``distance`` (to the robot's target), ``success`` (within ``capture_radius`` of it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import (
    Constraints,
    Scenario,
    non_negative,
    other_agents,
    part_attribute,
)
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints
from torchrl_safe_marl.envs.scenarios.obstacle_field import OBSTACLE_COLOR, ObstacleField  # noqa: F401 - colour re-exported
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.scenarios.targets import TARGET_COLOR, Targets  # noqa: F401 - colour re-exported
from torchrl_safe_marl.envs.world import World

_EPS = 1e-9


class Unicycle(Scenario):
    """Unicycle robots driving to the corners of a square without colliding.

    Args:
        n_agents: number of robots ``N`` (seed 001: 4).
        n_obstacles: number of static obstacles ``M``.
        obstacle_size: obstacle radius.
        robot_size: robot radius (seed: collision below 0.13 between centres).
        arena: half-widths of the arena (seed: 3.2 × 2, i.e. ``(1.6, 1.0)``).
        target_radius: distance of the targets from the centre (seed: 0.25).
        max_linear_speed: speed at ``a_v = ±1``.
        max_angular_speed: turn rate at ``a_ω = ±1``, rad per unit time.
        collision_penalty: reward penalty of a collision or of leaving the arena
            (seed: 5000 against a goal scale of 1000; 0: in the cost only).
        n_constraint_agents: other robots each robot has a collision constraint for,
            default ``min(2, N − 1)``.
        n_constraint_obstacles: obstacles each robot has a collision constraint for,
            default ``min(2, M)``.
        constraint_margin: clearance added to the sum of radii in the constraints.
        capture_radius: distance to the target that counts as reached.

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("unicycle", n_agents=4)
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> scenario.observation(world).shape
        (2, 4, 14)
    """

    name = "unicycle"
    target_size = 0.02
    n_obstacles = part_attribute("obstacles", "n_obstacles")
    obstacle_size = part_attribute("obstacles", "obstacle_size")
    obstacle_idx = part_attribute("obstacles", "idx")
    n_constraint_agents = part_attribute("collision", "n_constraint_agents")
    n_constraint_obstacles = part_attribute("collision", "n_constraint_obstacles")
    constraint_margin = part_attribute("collision", "constraint_margin")
    target_slice = part_attribute("target_marks", "target_slice")
    capture_radius = part_attribute("target_marks", "capture_radius")

    def __init__(
        self,
        n_agents: int = 4,
        n_obstacles: int = 0,
        obstacle_size: float = 0.1,
        robot_size: float = 0.065,
        arena: Sequence[float] = (1.6, 1.0),
        target_radius: float = 0.25,
        max_linear_speed: float = 0.5,
        max_angular_speed: float = np.pi,
        collision_penalty: float = 5.0,
        n_constraint_agents: int | None = None,
        n_constraint_obstacles: int | None = None,
        constraint_margin: float = 0.0,
        capture_radius: float = 0.05,
    ) -> None:
        super().__init__(n_agents)
        self.obstacles = ObstacleField(n_obstacles, obstacle_size, first=2 * self.n_agents)
        self.collision = CollisionConstraints(
            n_constraint_agents,
            n_constraint_obstacles,
            constraint_margin,
            agent_partners=self.n_agents - 1,
            n_obstacles=self.n_obstacles,
        )
        self.target_marks = Targets(self.n_agents, self.target_size, capture_radius)
        self._others = other_agents(self.n_agents)  # [N, N-1]
        self.arena = np.broadcast_to(np.asarray(arena, dtype=np.float64), (self.dim_p,)).copy()
        if (self.arena <= robot_size).any():
            raise ValueError(f"arena={tuple(arena)} must exceed robot_size={robot_size}")
        self.robot_size = float(robot_size)
        self.max_linear_speed = float(max_linear_speed)
        self.max_angular_speed = float(max_angular_speed)
        self.collision_penalty = non_negative("collision_penalty", collision_penalty)
        angle = -np.pi / 2 + 2 * np.pi * np.arange(self.n_agents) / self.n_agents
        self.targets = target_radius * np.stack([np.cos(angle), np.sin(angle)], axis=-1)  # [N, 2]
        self.heading = np.zeros((0, self.n_agents))  # θ, [B, N]

    def make_world(self, num_envs: int) -> World:
        spec = self.obstacles.entity_spec(
            self.n_agents,
            self.robot_size,
            mark_size=self.target_size,
            agent_max_speed=self.max_linear_speed,
        )
        self.heading = np.zeros((num_envs, self.n_agents))
        return World(num_envs=num_envs, n_agents=self.n_agents, entities=spec, dim_p=self.dim_p)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        num_reset, dim_p = len(env_ids), world.dim_p
        reach = self.arena - self.robot_size
        robots = place_apart(
            rng, num_reset, self.n_agents, -reach, reach, dim_p, 2 * self.robot_size
        )
        targets = np.broadcast_to(self.targets, (num_reset, *self.targets.shape))
        avoid = np.concatenate([robots, targets], axis=1)
        obstacles = self.obstacles.place(
            rng, -0.9 * self.arena, 0.9 * self.arena, self.robot_size, avoid
        )
        world.pos[env_ids] = np.concatenate([robots, targets, obstacles], axis=1)
        world.vel[env_ids] = 0.0
        self.heading[env_ids] = rng.uniform(-np.pi, np.pi, (num_reset, self.n_agents))

    # ---- dynamics ------------------------------------------------------------------
    def action_force(self, world: World, action: np.ndarray) -> np.ndarray:
        """Turn by ``ω·dt``, then the force giving the velocity ``v·(cos θ, sin θ)``.

        Advances the heading: the simulator calls it once per step, before the physics.
        """
        speed = action[..., 0] * self.max_linear_speed  # v, [B, N]
        turn = action[..., 1] * self.max_angular_speed  # ω, [B, N]
        self.heading = np.angle(np.exp(1j * (self.heading + turn * world.dt)))  # wrap to (−π, π]
        desired = speed[..., None] * np.stack([np.cos(self.heading), np.sin(self.heading)], -1)
        mass = world.entities.mass[: self.n_agents, None]  # [N, 1]
        return mass * (desired - (1.0 - world.damping) * world.agent_vel) / world.dt

    def force_gain(self, world: World) -> None:
        return None  # the velocity direction depends on the turn action

    # ---- the parts' per-step quantities ----------------------------------------------
    def to_target(self, world: World) -> np.ndarray:
        """Vector from each agent to its target, ``[B, N, D]``."""
        return self.target_marks.to_target(world)

    def goals(self, world: World) -> np.ndarray:
        """Each agent's target, ``[B, N, D]`` (a view of the world's state)."""
        return self.target_marks.goals(world)

    def target_distance(self, world: World) -> np.ndarray:
        """Distance of every agent to its own target, ``[B, N]``."""
        return self.target_marks.distance(world)

    def collisions(self, world: World) -> np.ndarray:
        """Number of agents and obstacles each agent overlaps, ``[B, N]``."""
        return self.obstacles.collisions_with_agents(world, self.n_agents)

    def entity_colors(self, world: World) -> np.ndarray:
        return self.target_marks.paint(self.obstacles.paint(super().entity_colors(world)))

    # ---- per-step quantities -------------------------------------------------------------
    def out_of_bounds(self, world: World) -> np.ndarray:
        """Whether a robot reaches past an arena wall, ``[B, N]``."""
        return world.memo(
            "out_of_bounds",
            lambda: (np.abs(world.agent_pos) + self.robot_size > self.arena).any(axis=-1),
        )

    def crashed(self, world: World) -> np.ndarray:
        """Whether a robot collides or leaves the arena, ``[B, N]``."""
        return (self.collisions(world) > 0) | self.out_of_bounds(world)

    def observation(self, world: World) -> np.ndarray:
        pos = world.agent_pos  # [B, N, 2]
        num_envs, n_agents = world.num_envs, self.n_agents
        other_rel = pos[:, self._others, :] - pos[:, :, None, :]  # [B, N, N-1, 2]
        obstacle_rel = world.pos[:, None, self.obstacle_idx, :] - pos[:, :, None, :]  # [B, N, M, 2]
        parts = [
            np.cos(self.heading)[..., None],
            np.sin(self.heading)[..., None],
            world.agent_vel,
            pos,
            self.to_target(world),
            other_rel.reshape(num_envs, n_agents, -1),
            obstacle_rel.reshape(num_envs, n_agents, -1),
        ]
        return np.concatenate(parts, axis=-1)

    def reward(self, world: World) -> np.ndarray:
        direction = self.to_target(world) / np.maximum(self.target_distance(world), _EPS)[..., None]
        approach = np.einsum("bnd,bnd->bn", world.agent_vel, direction) / self.max_linear_speed
        return approach - self.collision_penalty * self.crashed(world)

    def cost(self, world: World) -> np.ndarray:
        return super().cost(world) + self.out_of_bounds(world)

    def constraints(self, world: World) -> Constraints:
        return self.collision.constraints(
            world, None, obstacle_idx=self.obstacle_idx, boundary=self.arena
        )

    def info(self, world: World) -> dict[str, np.ndarray]:
        distance = self.target_distance(world)
        return {
            "collisions": self.collisions(world).astype(np.float64),
            "out_of_bounds": self.out_of_bounds(world).astype(np.float64),
            "distance": distance,
            "success": (distance < self.capture_radius).astype(np.float64),
        }

    def terminated(self, world: World) -> np.ndarray:
        return self.crashed(world).any(axis=-1)

    def extra_repr(self) -> str:
        return f"n_agents={self.n_agents}, n_obstacles={self.n_obstacles}"
