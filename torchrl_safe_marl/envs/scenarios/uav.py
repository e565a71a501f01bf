"""Multi-UAV target navigation in 3-D (seed 000, the Safe-MADDPG UAV talk).

Each of ``N`` UAVs flies to its own target. The action is the seed's
``a_i = {pitch_i, yaw_i}``: a thrust of constant magnitude ``accel`` pointed at
elevation ``θ = a_pitch·π/2`` and azimuth ``ψ = a_yaw·π``::

    F_i = accel · (cos θ cos ψ, cos θ sin ψ, sin θ),

integrated by the particle world (damping, speed limit ``max_speed``). The force is
not linear in the action; its torch twin :meth:`UAV.actuator`
(:class:`~torchrl_safe_marl.envs.actuators.ThrustActuator`) gives ``F(a)`` and the
closed-form ``∂F/∂a``, which the analytic constraint model linearizes at the proposed
action. With ``ground`` the arena is bounded below
by ``z = 0``: a UAV reaching it rests there (``p_z ← max(p_z, r)``, and
``v_z ← max(v_z, 0)`` while ``p_z ≤ r``).

Arena: UAVs and targets are drawn uniformly in the box ``x, y ∈ [−1, 1]``,
``z ∈ [r, 1]`` (``r = uav_size``), at least ``2r`` apart, and obstacles in
``x, y ∈ [−0.9, 0.9]``, ``z ∈ [0, 0.9]``, whatever ``N``. With ``density`` (UAVs per
unit volume) both boxes are scaled by one factor ``s`` on every axis, from the
floor up, so that the UAVs' box holds ``N`` UAVs at that density
(:func:`arena_scale`)::

    x, y ∈ [−s, s],  z ∈ [r, r + s·(1 − r)],  volume 4·(1 − r)·s³ = N / density;
    obstacles: x, y ∈ [−0.9·s, 0.9·s],  z ∈ [0, 0.9·s].

``density = 3 / (4·(1 − 0.1)) ≈ 0.833`` gives today's arena at ``N = 3`` and the
default ``uav_size``; ``density=None`` keeps the fixed box at every ``N``. With
``max_travel`` each target lies within ``±max_travel`` of its UAV's start on each
axis (clipped to the box), so that the distance to fly does not grow with the arena.

Observation of UAV ``i``, the seed's tuple ``{P_i, V_i, P_target, ∪_{j≠i} P_j}`` in
absolute coordinates::

    [p_i (3), v_i (3), p_target_i (3), p_j for every other UAV j in agent order (3·(N−1)),
     p_o for every obstacle (3·M)]

Reward ``"table"`` (seed 000's reward table), with ``α`` the angle between the UAV's
velocity and the direction to its target, and ``d, d_prev`` its distance to the
target after and before the step. The rows overlap (``α < 0.1`` also satisfies
``α < 1.5``); the most specific row applies, so a step earns one of::

    −4  if α ≥ 1.5 (also when the UAV is at rest: α is then taken as π/2)
    +10 if α < 0.1 and d < d_prev      −2 if α < 0.1 and d > d_prev
    +5  if 0.1 ≤ α < 1.5 and d < d_prev −2 if 0.1 ≤ α < 1.5 and d > d_prev
     0  if α < 1.5 and d = d_prev

plus ``−collision_penalty`` (seed: 10) for every UAV and obstacle overlapped.
Reward ``"shaped"``: ``−d − collision_penalty · collisions``. With
``collision_penalty = 0`` the collisions count in the cost only.

Cost (:meth:`.Scenario.cost`): the number of UAVs and obstacles the UAV overlaps (the
``collisions`` metric), plus, with ``ground``, 1 while it rests on the ground,
``p_z ≤ r`` (the ``ground_contact`` metric).

``d_prev`` is scenario state: :meth:`UAV.after_step` moves the distance of the state
before the step into ``prev_distance`` ``[B, N]`` and records the new one; a reset
sets both for the reset worlds, so the first step of an episode compares with its
start. One instance therefore drives one world.

Constraints (see :mod:`.constraints`): the ``n_constraint_agents`` nearest other UAVs,
the ``n_constraint_obstacles`` nearest obstacles, and with ``ground`` the floor
``r_i − q_i,z ≤ 0`` on the stopping point ``q``, published with their sensitivity to
the thrust, ``∂c(s')/∂F`` (``Constraints.force_jacobian``). They are written on the
coasting path, as in the 2-D world, and not on the next position: a UAV cannot stop,
and its next position is already fixed (mpe2 moves a particle with its old velocity),
so a one-step constraint on it gives the layer nothing to act on; the coasting path's
far end, the stopping point, moves by ``F·dt²/(m·d)`` each step, exactly linear in the
thrust, so a turn changes the path by as much as a force of the thrust's size would.
A UAV cannot take the zero force that keeps the 2-D constraints satisfiable, but it
can point its thrust away from a constraint (or brake by pointing it backwards); the
linearization at the proposed action finds that turn unless the thrust's sensitivity to
pitch and yaw is orthogonal to the constraint, as for two UAVs flying exactly head-on.

Info: ``collisions`` (UAVs and obstacles overlapped), ``distance`` (to the UAV's own
target), ``reached`` (within ``capture_radius`` of it; the per-agent reach and success
rates of :mod:`~torchrl_safe_marl.training.metrics` read it at the episode's end),
``success`` (the same flag, the metric every scenario has), ``angle`` (``α``), and with
``ground`` ``ground_contact``.
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.actuators import ThrustActuator
from torchrl_safe_marl.envs.scenarios.base import (
    Constraints,
    Scenario,
    non_negative,
    other_agents,
    part_attribute,
    positive,
)
from torchrl_safe_marl.envs.scenarios.constraints import stopping_points
from torchrl_safe_marl.envs.scenarios.local_observation import (
    KNNMode,
    LocalObservation,
    pairwise_distances,
    without_self,
)
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints
from torchrl_safe_marl.envs.scenarios.obstacle_field import OBSTACLE_COLOR, ObstacleField  # noqa: F401 - colour re-exported
from torchrl_safe_marl.envs.scenarios.placement import place_apart
from torchrl_safe_marl.envs.scenarios.targets import TARGET_COLOR, Targets  # noqa: F401 - colour re-exported
from torchrl_safe_marl.envs.world import World

REWARDS = ("table", "shaped")
_EPS = 1e-9

Box = tuple[tuple[float, float, float], tuple[float, float, float]]  # (low, high) corners


def arena_scale(n_agents: int, density: float, uav_size: float = 0.1) -> float:
    """Factor ``s`` that scales the fixed arena to hold ``n_agents`` UAVs at ``density``.

    The fixed box ``[−1, 1]² × [r, 1]`` has volume ``4·(1 − r)``; scaled by ``s`` on
    every axis it holds ``N`` UAVs per ``N / density`` of volume when::

        s = (N / (density · 4 · (1 − r)))^(1/3).

    Examples:
        >>> round(arena_scale(3, 3 / (4 * 0.9)), 12)  # today's arena at N = 3
        1.0
        >>> round(arena_scale(24, 3 / (4 * 0.9)), 12)  # 8 times the UAVs, twice the side
        2.0
    """
    return (n_agents / (density * 4.0 * (1.0 - uav_size))) ** (1.0 / 3.0)


def arena_boxes(scale: float | None, uav_size: float) -> tuple[Box, Box]:
    """The UAVs' and targets' box and the obstacles' box, scaled by ``scale`` from the
    floor up (``None``: the fixed boxes, exactly as they always were).

    Examples:
        >>> arena_boxes(None, 0.1)
        (((-1.0, -1.0, 0.1), (1.0, 1.0, 1.0)), ((-0.9, -0.9, 0.0), (0.9, 0.9, 0.9)))
        >>> arena_boxes(2.0, 0.5)[0]
        ((-2.0, -2.0, 0.5), (2.0, 2.0, 1.5))
    """
    if scale is None:
        return ((-1.0, -1.0, uav_size), (1.0, 1.0, 1.0)), ((-0.9, -0.9, 0.0), (0.9, 0.9, 0.9))
    top = uav_size + scale * (1.0 - uav_size)
    agents = ((-scale, -scale, uav_size), (scale, scale, top))
    obstacles = ((-0.9 * scale, -0.9 * scale, 0.0), (0.9 * scale, 0.9 * scale, 0.9 * scale))
    return agents, obstacles


class UAV(Scenario):
    """3-D target navigation of UAVs steered by pitch and yaw.

    Args:
        n_agents: number of UAVs ``N`` (seed 000: 3 and 5).
        n_obstacles: number of static obstacles ``M``.
        obstacle_size: obstacle radius.
        uav_size: UAV radius.
        accel: thrust per unit mass.
        max_speed: speed limit of the UAVs.
        reward: ``"table"`` (the seed's table) or ``"shaped"`` (negative distance).
        collision_penalty: reward penalty of each UAV or obstacle overlapped
            (seed: 10; 0: in the cost only).
        ground: bound the arena below by ``z = 0``.
        n_constraint_agents: other UAVs each UAV has a collision constraint for,
            the nearest by coasting-path distance, default ``min(4, N − 1)``.
        n_constraint_obstacles: obstacles each UAV has a collision constraint for,
            default ``min(2, M)``.
        constraint_margin: clearance added to the sum of radii in the constraints.
        capture_radius: distance to the target that counts as reached.
        density: UAVs per unit volume; the arena is scaled to hold ``N`` of them
            (module docstring; ``None``: the fixed arena at every ``N``).
        max_travel: each target within ``±max_travel`` of its UAV's start on each
            axis (``None``: anywhere in the arena).
        num_agent_neighbors: observe only this many other UAVs, the nearest
            (``None``: all of them).
        num_landmark_neighbors: observe only this many obstacles, the nearest
            (``None``: all of them); the UAV's own target is always observed.
        radius: observe only the other UAVs and obstacles within this distance
            (``None``: no limit).
        knn_mode: ``"compact"``: the observed UAVs and obstacles nearest first, their
            absolute positions zero padded to the counts above, so that the
            observation size does not depend on ``N``; ``"masked"``: the full layout,
            zeros for those not observed (:mod:`.local_observation`).

    Raises:
        ValueError: for a ``density`` or ``max_travel`` that is not a positive number,
            naming it.

    Examples:
        >>> from torchrl_safe_marl.envs.scenarios import make_scenario
        >>> scenario = make_scenario("uav", n_agents=3)
        >>> world = scenario.make_world(num_envs=2)
        >>> scenario.reset_world(world, np.arange(2), np.random.default_rng(0))
        >>> scenario.observation(world).shape
        (2, 3, 15)
        >>> dense = make_scenario("uav", n_agents=24, density=3 / (4 * 0.9))
        >>> dense.box[1][0]  # twice the side of the fixed arena
        2.0
    """

    name = "uav"
    dim_p = 3
    target_size = 0.05
    n_obstacles = part_attribute("obstacles", "n_obstacles")
    obstacle_size = part_attribute("obstacles", "obstacle_size")
    obstacle_idx = part_attribute("obstacles", "idx")
    n_constraint_agents = part_attribute("collision", "n_constraint_agents")
    n_constraint_obstacles = part_attribute("collision", "n_constraint_obstacles")
    constraint_margin = part_attribute("collision", "constraint_margin")
    target_slice = part_attribute("targets", "target_slice")
    capture_radius = part_attribute("targets", "capture_radius")

    def __init__(
        self,
        n_agents: int = 3,
        n_obstacles: int = 0,
        obstacle_size: float = 0.2,
        uav_size: float = 0.1,
        accel: float = 2.0,
        max_speed: float = 1.0,
        reward: str = "table",
        collision_penalty: float = 10.0,
        ground: bool = True,
        n_constraint_agents: int | None = None,
        n_constraint_obstacles: int | None = None,
        constraint_margin: float = 0.0,
        capture_radius: float = 0.1,
        density: float | None = None,
        max_travel: float | None = None,
        num_agent_neighbors: int | None = None,
        num_landmark_neighbors: int | None = None,
        radius: float | None = None,
        knn_mode: KNNMode = "compact",
    ) -> None:
        if n_constraint_agents is None:  # UAVs converge from every side: more than two
            n_constraint_agents = min(4, int(n_agents) - 1)
        super().__init__(n_agents)
        self.obstacles = ObstacleField(n_obstacles, obstacle_size, first=2 * self.n_agents)
        self.collision = CollisionConstraints(
            n_constraint_agents,
            n_constraint_obstacles,
            constraint_margin,
            agent_partners=self.n_agents - 1,
            n_obstacles=self.n_obstacles,
        )
        self.targets = Targets(self.n_agents, self.target_size, capture_radius)
        self._others = other_agents(self.n_agents)  # [N, N-1]
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; known: {REWARDS}")
        self.uav_size = float(uav_size)
        self.accel = float(accel)
        self.max_speed = float(max_speed)
        self.reward_kind = reward
        self.collision_penalty = non_negative("collision_penalty", collision_penalty)
        self.ground = ground
        self.density = positive("density", density, allow_none=True)
        self.max_travel = positive("max_travel", max_travel, allow_none=True)
        scale = None
        if self.density is not None:
            if not self.uav_size < 1.0:
                raise ValueError(f"uav_size must be below 1 with a density, got {uav_size}")
            scale = arena_scale(self.n_agents, self.density, self.uav_size)
        self.scale = 1.0 if scale is None else scale
        self.box, self.obstacle_box = arena_boxes(scale, self.uav_size)
        self.local_observation = LocalObservation(
            num_agent_neighbors, num_landmark_neighbors, radius, knn_mode
        )
        self.prev_distance = np.zeros((0, self.n_agents))  # [B, N] before the last step
        self._last_distance = np.zeros((0, self.n_agents))  # [B, N] at the last seen state

    @property
    def action_dim(self) -> int:
        return 2  # pitch, yaw

    def make_world(self, num_envs: int) -> World:
        spec = self.obstacles.entity_spec(
            self.n_agents, self.uav_size, mark_size=self.target_size, agent_max_speed=self.max_speed
        )
        self.prev_distance = np.zeros((num_envs, self.n_agents))
        self._last_distance = np.zeros((num_envs, self.n_agents))
        return World(num_envs=num_envs, n_agents=self.n_agents, entities=spec, dim_p=self.dim_p)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        num_reset, size = len(env_ids), self.uav_size
        low, high = self.box
        uavs = place_apart(rng, num_reset, self.n_agents, low, high, 3, 2.0 * size)  # [b, N, 3]
        target_low, target_high = low, high
        if self.max_travel is not None:  # each target's own box around its UAV's start
            target_low = np.maximum(uavs - self.max_travel, low)  # [b, N, 3]
            target_high = np.minimum(uavs + self.max_travel, high)
        targets = place_apart(rng, num_reset, self.n_agents, target_low, target_high, 3, 2.0 * size)
        avoid = np.concatenate([uavs, targets], axis=1)
        obstacles = self.obstacles.place(rng, *self.obstacle_box, size, avoid)
        world.pos[env_ids] = np.concatenate([uavs, targets, obstacles], axis=1)
        world.vel[env_ids] = 0.0
        distance = np.linalg.norm(uavs - targets, axis=-1)  # [b, N]
        self.prev_distance[env_ids] = distance
        self._last_distance[env_ids] = distance

    # ---- dynamics ------------------------------------------------------------------
    def action_force(self, world: World, action: np.ndarray) -> np.ndarray:
        pitch = action[..., 0] * (np.pi / 2.0)  # θ, [B, N]
        yaw = action[..., 1] * np.pi  # ψ, [B, N]
        direction = np.stack(
            [np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=-1
        )
        return self.accel * direction  # [B, N, 3]

    def force_gain(self, world: World) -> None:
        return None  # the thrust direction is not linear in (pitch, yaw)

    def after_step(self, world: World) -> None:
        if self.ground:
            pos, vel = world.agent_pos, world.agent_vel  # views, [B, N, 3]
            grounded = pos[..., 2] <= self.uav_size  # [B, N]
            pos[..., 2] = np.maximum(pos[..., 2], self.uav_size)
            vel[..., 2] = np.where(grounded, np.maximum(vel[..., 2], 0.0), vel[..., 2])
            world.state_changed()
        self.prev_distance = self._last_distance
        self._last_distance = self.target_distance(world).copy()

    # ---- the parts' per-step quantities ----------------------------------------------
    def to_target(self, world: World) -> np.ndarray:
        """Vector from each agent to its target, ``[B, N, D]``."""
        return self.targets.to_target(world)

    def goals(self, world: World) -> np.ndarray:
        """Each agent's target, ``[B, N, D]`` (a view of the world's state)."""
        return self.targets.goals(world)

    def target_distance(self, world: World) -> np.ndarray:
        """Distance of every agent to its own target, ``[B, N]``."""
        return self.targets.distance(world)

    def collisions(self, world: World) -> np.ndarray:
        """Number of agents and obstacles each agent overlaps, ``[B, N]``."""
        return self.obstacles.collisions_with_agents(world, self.n_agents)

    def entity_colors(self, world: World) -> np.ndarray:
        return self.targets.paint(self.obstacles.paint(super().entity_colors(world)))

    # ---- per-step quantities -------------------------------------------------------------
    def heading_angle(self, world: World) -> np.ndarray:
        """Angle ``α`` between each UAV's velocity and its target direction, ``[B, N]``."""

        def compute() -> np.ndarray:
            to_target = self.to_target(world)  # [B, N, 3]
            vel = world.agent_vel
            norms = np.linalg.norm(vel, axis=-1) * np.linalg.norm(to_target, axis=-1)
            cosine = np.einsum("bnd,bnd->bn", vel, to_target) / np.maximum(norms, _EPS)
            return np.arccos(np.clip(cosine, -1.0, 1.0))

        return world.memo("heading_angle", compute)

    def ground_contact(self, world: World) -> np.ndarray:
        """Whether a UAV rests on the ground, ``p_z ≤ r``, ``[B, N]`` (with ``ground`` only)."""
        return world.memo("ground_contact", lambda: world.agent_pos[..., 2] <= self.uav_size)

    def reached(self, world: World) -> np.ndarray:
        """Whether each UAV is within ``capture_radius`` of its target, ``[B, N]``."""
        return self.target_distance(world) < self.capture_radius

    def cost(self, world: World) -> np.ndarray:
        if not self.ground:
            return super().cost(world)
        return super().cost(world) + self.ground_contact(world)

    def observation(self, world: World) -> np.ndarray:
        pos = world.agent_pos  # [B, N, 3]
        num_envs, n_agents = world.num_envs, self.n_agents
        obstacles = world.pos[:, self.obstacle_idx, :]  # [B, M, 3]
        local = self.local_observation
        if local.is_full:
            others = pos[:, self._others, :]  # [B, N, N-1, 3]
            obstacles = np.broadcast_to(
                obstacles[:, None], (num_envs, n_agents, self.n_obstacles, 3)
            )
        else:
            # the same slots as navigation's, filled with absolute positions
            agent_slots = local.agent_slots(without_self(pairwise_distances(pos, pos)))
            others = agent_slots.relabel(self._others).gather(pos)  # [B, N, S_a, 3]
            obstacle_slots = local.landmark_slots(pairwise_distances(pos, obstacles))
            obstacles = obstacle_slots.gather(obstacles)  # [B, N, S_o, 3]
        parts = [
            pos,
            world.agent_vel,
            world.pos[:, self.target_slice],
            others.reshape(num_envs, n_agents, -1),
            obstacles.reshape(num_envs, n_agents, -1),
        ]
        return np.concatenate(parts, axis=-1)

    def table_reward(self, world: World) -> np.ndarray:
        """The seed's heading/progress table, most specific row, ``[B, N]``."""
        angle = self.heading_angle(world)
        distance = self.target_distance(world)
        progress = np.sign(self.prev_distance - distance)  # +1 closer, −1 farther, [B, N]
        gain = np.where(angle < 0.1, 10.0, 5.0)
        aligned = np.where(progress > 0, gain, np.where(progress < 0, -2.0, 0.0))
        return np.where(angle >= 1.5, -4.0, aligned)

    def reward(self, world: World) -> np.ndarray:
        penalty = self.collision_penalty * self.collisions(world)
        if self.reward_kind == "table":
            return self.table_reward(world) - penalty
        return -self.target_distance(world) - penalty

    def actuator(self) -> ThrustActuator:
        return ThrustActuator(self.accel)

    def constraints(self, world: World) -> Constraints:
        # unit force gain: the jacobian is ∂c(s')/∂F, the thrust map is the actuator's
        collision = self.collision.constraints(world, 1.0, obstacle_idx=self.obstacle_idx)
        terms = [Constraints(collision.value, None, collision.partner, collision.jacobian)]
        if self.ground:
            # r − q_z ≤ 0 on the stopping point q, ∂q′/∂F = dt²/(m·d)
            floor = self.uav_size - stopping_points(world)[:, : self.n_agents, 2]  # [B, N]
            gain = world.dt**2 / (world.entities.mass[: self.n_agents] * world.damping)  # [N]
            floor_jacobian = np.zeros((world.num_envs, self.n_agents, 1, 3))
            floor_jacobian[..., 0, 2] = -gain
            partner = np.full(floor.shape + (1,), -1)
            terms.append(Constraints(floor[..., None], None, partner, floor_jacobian))
        return Constraints.cat(*terms)

    def info(self, world: World) -> dict[str, np.ndarray]:
        reached = self.reached(world).astype(np.float64)
        info = {
            "collisions": self.collisions(world).astype(np.float64),
            "distance": self.target_distance(world),
            "reached": reached,
            "success": reached,
            "angle": self.heading_angle(world),
        }
        if self.ground:
            info["ground_contact"] = self.ground_contact(world).astype(np.float64)
        return info

    def extra_repr(self) -> str:
        text = (
            f"n_agents={self.n_agents}, n_obstacles={self.n_obstacles}, reward={self.reward_kind!r}"
        )
        if self.density is not None:
            text += f", density={self.density}, scale={self.scale:.3g}"
        if self.max_travel is not None:
            text += f", max_travel={self.max_travel}"
        return text
