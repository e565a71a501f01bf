"""A swarm of PyFlyt QuadX quadcopters flying to their targets, as a PettingZoo ``ParallelEnv``.

Built on PyFlyt's multi-agent QuadX base env (``PyFlyt.pz_envs.quadx_envs``): its
``Aviary`` simulates each drone on PyBullet (motors with lag and noise, drag, rigid
bodies, contacts) under PyFlyt's cascaded flight controller in velocity mode
(``flight_mode=6``: the setpoint is ``vx, vy, yaw rate, vz``). PyBullet runs headless
(``DIRECT``).

Each agent ``agent_i`` commands its horizontal velocity, ``a_i ∈ [−1, 1]²`` times
``max_speed``; the env holds the altitude (``vz = altitude_gain · (altitude − z)``) and
the heading (yaw rate 0). Per agent step the aviary takes ``120 / agent_hz`` control
steps, and a drone touching anything (another drone, a fallen one, the floor) during
any of them is lost: it is terminated (PettingZoo removes it from ``agents``) and
disarmed, so it falls. The episode is truncated after ``max_duration_seconds``.

Observation of agent ``i`` (float32, world frame, metres, m/s, radians): its position
(3), velocity (3), attitude (roll, pitch: 2), its last action (2), the horizontal offset
to its target (2), then for each of its ``K`` nearest drones, nearest first, their
relative position (3) and velocity (3). The attitude and the last action are the state
of the flight controller between command and motion (a QuadX answers a command about a
second late): without them the next step's motion is not a function of the observation.

Reward: the progress towards the target over the step (metres, horizontal), minus
``collision_penalty`` (10, seed 000's) when the drone is lost.

``info`` of each live agent, the keys our own envs publish (:mod:`..torchrl`):

=========================  ========  ==================================================
key                        shape     meaning
=========================  ========  ==================================================
``constraint``             ``[K]``   ``clearance − distance`` to the K nearest drones (safe iff ≤ 0)
``constraint_jacobian``    ``[K, 2]`` first-order change per unit action (:mod:`.constraints`)
``constraint_partner``     ``[K]``   index of the drone each constraint is against
``cost``                   ``[]``    contacts this step (1 when the drone was lost)
``position``, ``velocity`` ``[3]``   state
``goal``                   ``[3]``   target (at the flight altitude)
``distance``               ``[]``    horizontal distance to the target
``reached``                ``[]``    1 within ``goal_radius`` of the target
=========================  ========  ==================================================
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

import numpy as np
from gymnasium import spaces

from torchrl_safe_marl.envs.quadrotor.constraints import pair_constraints
from torchrl_safe_marl.envs.quadrotor.targets import TARGET_MODES, placement

try:
    from PyFlyt.pz_envs.quadx_envs.ma_quadx_base_env import MAQuadXBaseEnv
except ImportError as error:  # the optional extra
    raise ImportError(
        "the quadrotor swarm needs PyFlyt: pip install 'torchrl_safe_marl[pyflyt]'"
    ) from error

CONTROL_HZ = 120  # PyFlyt's QuadX control rate: one aviary step
VELOCITY_MODE = 6  # PyFlyt's flight mode: vx, vy, yaw rate, vz


def _positive(name: str, value: float) -> float:
    if not value > 0:
        raise ValueError(f"{name} must be positive, got {value}")
    return float(value)


class QuadXSwarmEnv(MAQuadXBaseEnv):
    """N PyFlyt QuadX drones, each flying to its own target (see the module docstring).

    Args:
        n_agents: ``N``, at least 2.
        targets: ``"swap"`` (the antipodal swap on a circle) or ``"random"``.
        radius: the swap's circle radius, or the half-width of the random square (m).
        n_constraints: ``K``, nearest drones constrained against, in ``[1, N − 1]``
            (default ``min(2, N − 1)``).
        clearance: the smallest safe centre distance (m); a QuadX's collision box is
            9 cm wide.
        horizon: the constraints' look-ahead (s), :mod:`.constraints`.
        lag: the time constant of PyFlyt's velocity response the constraints assume (s);
            the default is the QuadX's stopping distance over its speed (a drone
            commanded to hover stops ``lag · v`` ahead); 0 with ``horizon`` one agent
            step gives the literal first-order model.
        max_speed: the velocity command of a unit action (m/s).
        altitude: the flight altitude (m).
        altitude_gain: the altitude hold's gain (1/s).
        goal_radius: distance within which a target counts as reached (m).
        min_separation: smallest distance between random starts or targets (m).
        collision_penalty: reward lost when a drone is lost.
        max_duration_seconds: episode length (s).
        agent_hz: agent steps per second, a divisor of 120.
        seed: seed of the placements and of PyFlyt's motor noise (``reset(seed=…)``
            reseeds).

    ``reset(options={"start": [N, 2], "goal": [N, 2]})`` places the drones and their
    targets by hand (horizontal positions, at the flight altitude).

    Examples:
        >>> env = QuadXSwarmEnv(n_agents=2, max_duration_seconds=1.0)
        >>> observations, infos = env.reset(seed=0)
        >>> observations["agent_0"].shape, infos["agent_0"]["constraint_jacobian"].shape
        ((18,), (1, 2))
    """

    metadata = {"render_modes": [], "name": "quadx_swarm", "is_parallelizable": True}

    def __init__(
        self,
        n_agents: int = 4,
        targets: str = "swap",
        radius: float = 2.0,
        n_constraints: int | None = None,
        clearance: float = 0.25,
        horizon: float = 2.0,
        lag: float = 0.65,
        max_speed: float = 1.0,
        altitude: float = 1.0,
        altitude_gain: float = 1.0,
        goal_radius: float = 0.2,
        min_separation: float = 0.5,
        collision_penalty: float = 10.0,
        max_duration_seconds: float = 10.0,
        agent_hz: int = 10,
        seed: int | None = None,
    ) -> None:
        if int(n_agents) != n_agents or n_agents < 2:
            raise ValueError(f"n_agents must be an integer of at least 2, got {n_agents}")
        n_agents = int(n_agents)
        if targets not in TARGET_MODES:
            raise ValueError(f"unknown targets {targets!r}; known: {', '.join(TARGET_MODES)}")
        n_constraints = min(2, n_agents - 1) if n_constraints is None else n_constraints
        if int(n_constraints) != n_constraints or not 1 <= n_constraints <= n_agents - 1:
            raise ValueError(
                f"n_constraints={n_constraints} must be an integer in [1, n_agents - 1 = "
                f"{n_agents - 1}]"
            )
        if int(agent_hz) != agent_hz or agent_hz < 1 or CONTROL_HZ % int(agent_hz):
            raise ValueError(f"agent_hz must divide {CONTROL_HZ}, got {agent_hz}")
        for name, value in (
            ("radius", radius),
            ("clearance", clearance),
            ("max_speed", max_speed),
            ("altitude", altitude),
            ("altitude_gain", altitude_gain),
            ("goal_radius", goal_radius),
            ("min_separation", min_separation),
            ("max_duration_seconds", max_duration_seconds),
        ):
            _positive(name, value)
        if collision_penalty < 0:
            raise ValueError(f"collision_penalty must be non-negative, got {collision_penalty}")
        if lag < 0:
            raise ValueError(f"lag must be non-negative, got {lag}")
        self.horizon = _positive("horizon", horizon)
        self.dt = 1.0 / int(agent_hz)
        self.lag = float(lag)
        super().__init__(
            start_pos=np.zeros((n_agents, 3)),
            start_orn=np.zeros((n_agents, 3)),
            flight_mode=VELOCITY_MODE,
            max_duration_seconds=float(max_duration_seconds),
            angle_representation="euler",
            agent_hz=int(agent_hz),
            render_mode=None,
        )
        self.n_agents = n_agents
        self.targets = targets
        self.radius = float(radius)
        self.n_constraints = int(n_constraints)
        self.clearance = float(clearance)
        self.max_speed = float(max_speed)
        self.altitude = float(altitude)
        self.altitude_gain = float(altitude_gain)
        self.goal_radius = float(goal_radius)
        self.min_separation = float(min_separation)
        self.collision_penalty = float(collision_penalty)
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agent_name_mapping = {name: i for i, name in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self._action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        size = 12 + 6 * self.n_constraints
        self._observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self._rng = np.random.default_rng(seed)

    def observation_space(self, agent: Any = None) -> spaces.Box:
        return self._observation_space

    def action_space(self, agent: Any = None) -> spaces.Box:
        return self._action_space

    # ---- PettingZoo API ------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        start, goal = placement(
            self.targets, self.n_agents, self.radius, self.min_separation, self._rng
        )
        options = options or {}
        start = self._placed(options, "start", start)
        goal = self._placed(options, "goal", goal)
        height = np.full((self.n_agents, 1), self.altitude)
        self.start_pos = np.hstack([start, height])
        self.goal = np.hstack([goal, height])  # [N, 3]
        with contextlib.redirect_stdout(io.StringIO()):  # the Aviary prints a cursor move
            self.begin_reset(int(self._rng.integers(2**31)))
        self.end_reset()
        self.lost = np.zeros(self.n_agents, dtype=bool)
        self.last_action = np.zeros((self.n_agents, 2))
        self._read_state()
        self.distance = self._goal_distance()
        contacts = np.zeros(self.n_agents)
        return self._observations(), self._infos(contacts)

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[dict, dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict]]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        missing = [name for name in self.agents if name not in actions]
        if missing:
            raise ValueError(f"no action given for agent(s) {missing}")
        action = np.zeros((self.n_agents, 2))  # a lost drone commands nothing
        for name in self.agents:
            value = np.asarray(actions[name], dtype=np.float64)
            if value.shape != (2,):
                raise ValueError(f"action of {name} has shape {value.shape}; expected (2,)")
            action[self.agent_name_mapping[name]] = value
        reward, contacts = self.step_arrays(action)
        truncated = self.step_count >= self.max_steps
        observations = self._observations()
        infos = self._infos(contacts.astype(np.float64))
        rewards = {name: float(reward[self.agent_name_mapping[name]]) for name in self.agents}
        terminations = {name: bool(contacts[self.agent_name_mapping[name]]) for name in self.agents}
        truncations = dict.fromkeys(self.agents, bool(truncated))
        self.agents = [
            name for name in self.agents if not (terminations[name] or truncations[name])
        ]
        return observations, rewards, terminations, truncations, infos

    def step_arrays(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One agent step of every drone, the array form of :meth:`step`.

        Args:
            action: ``[N, 2]``, clipped to ``[−1, 1]``; a lost drone's is ignored.

        Returns:
            The reward ``[N]`` (0 for a drone lost before this step) and the contacts
            ``[N]`` (bool: the drones lost in this step).
        """
        was_lost = self.lost.copy()
        self.last_action = np.where(was_lost[:, None], 0.0, np.clip(action, -1.0, 1.0))
        setpoints = np.zeros((self.n_agents, 4))  # vx, vy, yaw rate, vz
        setpoints[:, :2] = self.max_speed * self.last_action
        climb = self.altitude_gain * (self.altitude - self.position[:, 2])
        setpoints[:, 3] = np.clip(climb, -self.max_speed, self.max_speed)
        self.aviary.set_all_setpoints(setpoints)
        ids = [drone.Id for drone in self.aviary.drones]
        contacts = np.zeros(self.n_agents, dtype=bool)
        for _ in range(self.env_step_ratio):  # contacts are cleared every aviary step
            self.aviary.step()
            contacts |= self.aviary.contact_array[ids].any(axis=1)
        self.step_count += 1
        contacts &= ~was_lost  # a lost drone's contacts are not counted again
        self.lost |= contacts
        if contacts.any():  # lost drones fall
            self.aviary.set_armed([not lost for lost in self.lost])
        self._read_state()
        distance = self._goal_distance()
        progress = self.distance - distance
        self.distance = distance
        reward = np.where(was_lost, 0.0, progress - self.collision_penalty * contacts)
        return reward, contacts

    def observation_rows(self) -> np.ndarray:
        """Every drone's observation, lost ones included, ``[N, 12 + 6K]`` (float32)."""
        partner = self.constraints.partner  # [N, K]
        relative_position = self.position[partner] - self.position[:, None]  # [N, K, 3]
        relative_velocity = self.velocity[partner] - self.velocity[:, None]  # [N, K, 3]
        return np.concatenate(
            [
                self.position,
                self.velocity,
                self.attitude,
                self.last_action,
                self.goal[:, :2] - self.position[:, :2],
                np.concatenate([relative_position, relative_velocity], axis=2).reshape(
                    self.n_agents, -1
                ),
            ],
            axis=1,
        ).astype(np.float32)

    def close(self) -> None:
        """Disconnect PyBullet."""
        super().close()

    # ---- helpers -----------------------------------------------------------------------
    def _placed(self, options: dict[str, Any], name: str, default: np.ndarray) -> np.ndarray:
        """``options[name]`` (horizontal positions ``[N, 2]``) if given, else ``default``."""
        if name not in options:
            return default
        value = np.asarray(options[name], dtype=np.float64)
        if value.shape != (self.n_agents, 2):
            raise ValueError(
                f"options[{name!r}] has shape {value.shape}; expected ({self.n_agents}, 2)"
            )
        return value

    def _read_state(self) -> None:
        """Positions and world-frame velocities of every drone, ``[N, 3]``, and the constraints."""
        aviary = self.aviary
        self.position = np.array([drone.state[3] for drone in aviary.drones])
        self.attitude = np.array([drone.state[1][:2] for drone in aviary.drones])  # roll, pitch
        self.velocity = np.array([aviary.getBaseVelocity(drone.Id)[0] for drone in aviary.drones])
        self.constraints = pair_constraints(
            self.position,
            self.velocity,
            self.n_constraints,
            self.clearance,
            self.max_speed,
            self.horizon,
            self.lag,
            self.dt,
        )

    def _goal_distance(self) -> np.ndarray:
        return np.linalg.norm(self.goal[:, :2] - self.position[:, :2], axis=1)  # [N]

    def _observations(self) -> dict[str, np.ndarray]:
        rows = self.observation_rows()
        return {name: rows[self.agent_name_mapping[name]] for name in self.agents}

    def _infos(self, contacts: np.ndarray) -> dict[str, dict]:
        constraints = self.constraints
        infos = {}
        for name in self.agents:
            i = self.agent_name_mapping[name]
            infos[name] = {
                "constraint": constraints.value[i].astype(np.float32),
                "constraint_jacobian": constraints.jacobian[i].astype(np.float32),
                "constraint_partner": constraints.partner[i].astype(np.int64),
                "cost": float(contacts[i]),
                "position": self.position[i].astype(np.float32),
                "velocity": self.velocity[i].astype(np.float32),
                "goal": self.goal[i].astype(np.float32),
                "distance": float(self.distance[i]),
                "reached": float(self.distance[i] < self.goal_radius),
            }
        return infos
