"""ORCA (RVO2) as a non-learning baseline controller for the 2-D particle world.

:class:`ORCAController` steers every agent toward its own goal with Optimal Reciprocal
Collision Avoidance (van den Berg, Guy, Lin & Manocha 2011, "Reciprocal n-body
collision avoidance", the RVO2 library), through the ``pyrvo`` bindings
(``pip install ".[orca]"``). Each call, for each world:

1. ORCA gets each agent's current velocity ``v`` and, as its position, the position
   ``p + v·dt`` at which a new velocity starts to act (our world moves by the old
   velocity first, mpe2 ``core.World.integrate_state``);
2. its preferred velocity points at its goal ``g`` with speed
   ``min(v_max, ‖g − p − v·dt‖/dt)``, so that it stops there, turned clockwise by a
   small angle: ORCA deadlocks on exact symmetry (two agents head-on stop face to
   face), and a common turn makes them keep right (RVO2's examples perturb the
   preferred velocity at random instead);
3. one ORCA step gives the collision-free velocity ``v*`` closest to the preferred one;
4. the force action makes the world's next velocity ``v*``: the world integrates
   ``v' = v·(1 − damping) + (accel·a/mass)·dt`` (then clips the speed at ``v_max``), so

   ``a = clip((v* − (1 − damping)·v)·mass/(accel·dt), −1, 1)``,

   a proportional force controller tracking ``v*``. ``v'`` moves along ``a`` by the
   same factor in both coordinates, so the clipped action gives the ``v'`` nearest to
   ``v*`` that the action box allows.

The controller reads only the state keys the env publishes, ``(group, "position")``,
``(group, "velocity")`` and ``(group, "goal")``, and writes ``(group, "action")``.
ORCA sees the agents of the group only: no obstacles, no other groups.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

_MIN_DISTANCE = 1e-9  # guards the direction to a goal already reached

PerAgent = float | Sequence[float] | np.ndarray  # a scalar, or one value per agent [N]


def _import_pyrvo() -> Any:
    """The ``pyrvo`` module, or an ``ImportError`` saying how to install it."""
    try:
        import pyrvo
    except ImportError as error:
        raise ImportError('ORCAController needs pyrvo: pip install ".[orca]"') from error
    return pyrvo


class ORCAController(TensorDictModuleBase):
    """ORCA toward each agent's goal, tracked by a proportional force controller.

    One ``pyrvo.RVOSimulator`` per world is kept between calls; it is built anew when
    the number of agents changes and at an episode start (``is_init_key`` set, where
    the tensordict has it), so that an episode's actions do not depend on the
    episodes before it (the simulator's k-d tree keeps its agent order from earlier
    steps, which can settle ties between equally distant neighbours differently).
    Every other quantity ORCA uses (positions, velocities, preferred velocities) is
    set anew at every call.

    Args:
        radius: radius of each agent (a scalar or one per agent, ``[N]``).
        max_speed: speed limit of each agent, also ORCA's (scalar or ``[N]``).
        dt: the world's integration step, also ORCA's time step.
        damping: the world's velocity damping per step.
        accel: force per unit action, ``F = accel·a`` (scalar or ``[N]``).
        mass: mass of each agent (scalar or ``[N]``). Defaults to ``1.0``.

    Keyword Args:
        neighbor_dist (float, optional): ORCA's neighbour range (centre to centre).
            Defaults to ``2·max_speed·time_horizon + 2·(radius + radius_margin)``, the
            farthest neighbour that can be met within the horizon.
        max_neighbors (int): most neighbours ORCA considers per agent. Defaults to ``10``.
        time_horizon (float): ORCA's horizon for other agents. Defaults to ``1.0``.
        time_horizon_obst (float): ORCA's horizon for obstacles (none are added).
            Defaults to ``1.0``.
        radius_margin (float): safety margin, ORCA's radius being
            ``radius + radius_margin``. Defaults to ``0.0``.
        symmetry_break_angle (float): clockwise turn of every preferred velocity,
            in radians. Defaults to ``0.01``.
        group (str): the agents' group. Defaults to ``"agents"``.
        is_init_key (NestedKey): the episode-start flag. Defaults to ``"is_init"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> controller = ORCAController(radius=0.1, max_speed=1.0, dt=0.1, damping=0.25, accel=5.0)
        >>> td = TensorDict(
        ...     {
        ...         "agents": {
        ...             "position": torch.tensor([[[-1.0, 0.0], [1.0, 0.0]]]),  # [B, N, 2]
        ...             "velocity": torch.zeros(1, 2, 2),
        ...             "goal": torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]]),
        ...         }
        ...     },
        ...     batch_size=[1],
        ... )
        >>> action = controller(td)["agents", "action"]
        >>> action.shape
        torch.Size([1, 2, 2])
        >>> bool(action.abs().max() <= 1.0)
        True
    """

    def __init__(
        self,
        radius: PerAgent,
        max_speed: PerAgent,
        dt: float,
        damping: float,
        accel: PerAgent,
        mass: PerAgent = 1.0,
        *,
        neighbor_dist: float | None = None,
        max_neighbors: int = 10,
        time_horizon: float = 1.0,
        time_horizon_obst: float = 1.0,
        radius_margin: float = 0.0,
        symmetry_break_angle: float = 0.01,
        group: str = "agents",
        is_init_key: NestedKey = "is_init",
    ) -> None:
        super().__init__()
        _import_pyrvo()  # fail at construction, not at the first step
        self.radius = _per_agent("radius", radius)
        self.max_speed = _per_agent("max_speed", max_speed)
        self.accel = _per_agent("accel", accel)
        self.mass = _per_agent("mass", mass)
        if not np.isfinite(self.max_speed).all():
            raise ValueError("max_speed must be finite (ORCA bounds the speed it returns)")
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.dt = float(dt)
        self.damping = float(damping)
        self.max_neighbors = int(max_neighbors)
        self.time_horizon = float(time_horizon)
        self.time_horizon_obst = float(time_horizon_obst)
        self.radius_margin = float(radius_margin)
        self.symmetry_break_angle = float(symmetry_break_angle)
        orca_radius = self.radius + self.radius_margin
        if neighbor_dist is None:
            neighbor_dist = float(np.max(2 * self.max_speed * self.time_horizon + 2 * orca_radius))
        self.neighbor_dist = float(neighbor_dist)
        self.position_key: NestedKey = (group, "position")
        self.velocity_key: NestedKey = (group, "velocity")
        self.goal_key: NestedKey = (group, "goal")
        self.action_key: NestedKey = (group, "action")
        self.is_init_key = is_init_key
        self.in_keys = [self.position_key, self.velocity_key, self.goal_key]
        self.out_keys = [self.action_key]
        self._simulators: list[Any] = []  # one pyrvo.RVOSimulator per world, or None

    @classmethod
    def for_env(cls, env: Any, group: str = "agents", **orca_options: Any) -> ORCAController:
        """An ORCA controller with the physics of a :class:`~.ParticleEnv`.

        Reads the agents' radius, mass and speed limit and the world's ``dt`` and
        damping from ``env.simulator.world``, and the force per unit action from the
        scenario (:meth:`.Scenario.force_gain`, ``accel`` unless the scenario sets
        one per agent). An agent without a speed limit gets its terminal speed under
        full force, ``accel·dt/(mass·damping)``. A TorchRL ``TransformedEnv`` is
        unwrapped through ``base_env``.

        Args:
            env: a ``ParticleEnv`` of a 2-D scenario whose action is a force
                (``action_format="force"``), possibly transformed.
            group: the agents' group. Defaults to ``"agents"``.
            **orca_options: further constructor arguments (``time_horizon``,
                ``radius_margin``, …), which also override what is read from the env.

        Raises:
            ValueError: for a scenario that is not 2-D or whose action is not a force.
        """
        while hasattr(env, "base_env"):
            env = env.base_env
        simulator, scenario = env.simulator, env.scenario
        world = simulator.world
        if world.dim_p != 2:
            raise ValueError(f"ORCA is 2-D; scenario {scenario.name!r} has dim_p={world.dim_p}")
        gain = scenario.force_gain(world)
        if gain is None or simulator.action_format != "force":
            raise ValueError(
                f"scenario {scenario.name!r} with action_format={simulator.action_format!r}: "
                "the action is not a force accel·a"
            )
        agents = np.arange(world.n_agents)[env.group_map[group]]
        accel = np.broadcast_to(np.asarray(gain, dtype=np.float64), (world.n_agents,))[agents]
        mass = world.entities.mass[agents]
        max_speed = world.entities.max_speed[agents]
        terminal_speed = accel * world.dt / (mass * world.damping)  # inf without damping
        options: dict[str, Any] = {
            "radius": world.entities.size[agents],
            "max_speed": np.where(np.isfinite(max_speed), max_speed, terminal_speed),
            "dt": world.dt,
            "damping": world.damping,
            "accel": accel,
            "mass": mass,
            "group": group,
        }
        options.update(orca_options)
        return cls(**options)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        position = tensordict.get(self.position_key)  # [*B, N, 2]
        batch_shape, n_agents = position.shape[:-2], position.shape[-2]

        def worlds(key: NestedKey) -> np.ndarray:
            value = tensordict.get(key).detach().cpu().to(torch.float64).numpy()
            return value.reshape(-1, n_agents, 2)  # [W, N, 2], W worlds

        pos, vel, goal = worlds(self.position_key), worlds(self.velocity_key), worlds(self.goal_key)
        num_worlds = len(pos)
        new_episode = np.zeros(num_worlds, dtype=bool)  # [W]
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is not None:
            new_episode = is_init.detach().cpu().numpy().reshape(num_worlds, -1).any(-1)
        if len(self._simulators) != num_worlds:
            self._simulators = [None] * num_worlds

        max_speed = np.broadcast_to(self.max_speed, (n_agents,))[:, None]  # [N, 1]
        start = pos + vel * self.dt  # where the next velocity starts to act, [W, N, 2]
        to_goal = goal - start
        distance = np.linalg.norm(to_goal, axis=-1, keepdims=True)  # [W, N, 1]
        pref_speed = np.minimum(max_speed, distance / self.dt)
        pref_velocity = to_goal * (pref_speed / np.maximum(distance, _MIN_DISTANCE))
        cos, sin = np.cos(self.symmetry_break_angle), np.sin(self.symmetry_break_angle)
        pref_x, pref_y = pref_velocity[..., 0], pref_velocity[..., 1]
        pref_velocity = np.stack([cos * pref_x + sin * pref_y, cos * pref_y - sin * pref_x], -1)

        v_star = np.empty_like(vel)  # [W, N, 2]
        for world in range(num_worlds):
            v_star[world] = self._orca_velocity(
                world, start[world], vel[world], pref_velocity[world], bool(new_episode[world])
            )

        # mpe2 core.World.integrate_state: v' = v·(1 − damping) + (accel·a/mass)·dt
        gain = np.broadcast_to(self.accel / self.mass, (n_agents,))[:, None]  # [N, 1]
        action = (v_star - (1.0 - self.damping) * vel) / (gain * self.dt)
        action = np.clip(action, -1.0, 1.0).reshape(*batch_shape, n_agents, 2)
        tensordict.set(
            self.action_key,
            torch.as_tensor(action, dtype=position.dtype, device=position.device),
        )
        return tensordict

    def _orca_velocity(
        self,
        world: int,
        position: np.ndarray,
        velocity: np.ndarray,
        pref_velocity: np.ndarray,
        new_episode: bool,
    ) -> np.ndarray:
        """One ORCA step of world ``world``: the new velocity of every agent, ``[N, 2]``."""
        n_agents = len(position)
        simulator = self._simulators[world]
        positions, velocities = position.tolist(), velocity.tolist()
        if simulator is None or new_episode or simulator.get_num_agents() != n_agents:
            # a new simulator: pyrvo's clear_agents leaves stale agents in its k-d tree
            simulator = self._simulators[world] = self._build(positions, velocities)
        else:
            set_position, set_velocity = simulator.set_agent_position, simulator.set_agent_velocity
            for agent in range(n_agents):
                set_position(agent, positions[agent])
                set_velocity(agent, velocities[agent])
        set_pref_velocity = simulator.set_agent_pref_velocity
        for agent, preferred in enumerate(pref_velocity.tolist()):
            set_pref_velocity(agent, preferred)
        simulator.do_step()
        get_velocity = simulator.get_agent_velocity
        return np.array([get_velocity(agent).to_tuple() for agent in range(n_agents)])

    def _build(self, positions: list[list[float]], velocities: list[list[float]]) -> Any:
        """A simulator holding the agents at ``positions`` with ``velocities`` (agent
        ``i`` of the group is ORCA's agent ``i``)."""
        pyrvo = _import_pyrvo()
        n_agents = len(positions)
        radius = np.broadcast_to(self.radius + self.radius_margin, (n_agents,)).tolist()
        max_speed = np.broadcast_to(self.max_speed, (n_agents,)).tolist()
        simulator = pyrvo.RVOSimulator()
        simulator.set_time_step(self.dt)
        for agent in range(n_agents):
            simulator.add_agent(
                positions[agent],
                self.neighbor_dist,
                self.max_neighbors,
                self.time_horizon,
                self.time_horizon_obst,
                radius[agent],
                max_speed[agent],
                velocities[agent],
            )
        return simulator

    def __getstate__(self) -> dict[str, Any]:
        # pyrvo simulators cannot be copied or pickled; a copy builds its own
        state = dict(super().__getstate__())
        state["_simulators"] = []
        return state


def _per_agent(name: str, value: PerAgent) -> np.ndarray:
    """``value`` as a float64 scalar array or a ``[N]`` array of positive values."""
    array = np.asarray(value, dtype=np.float64)
    if array.ndim > 1:
        raise ValueError(f"{name} must be a scalar or one value per agent, got shape {array.shape}")
    if not (array > 0).all():
        raise ValueError(f"{name} must be positive, got {value}")
    return array
