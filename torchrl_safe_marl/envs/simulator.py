"""Episode bookkeeping over a batched world: reset, step, seeding, time limits.

:class:`ParticleSimulator` is the numpy core shared by the TorchRL env
(:class:`~torchrl_safe_marl.envs.torchrl.ParticleEnv`, ``B`` worlds) and the
PettingZoo adapter (one world). It validates actions, advances the physics, and
collects what the scenario reports.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from torchrl_safe_marl.envs.action_layout import ACTION_FORMATS, ActionLayout
from torchrl_safe_marl.envs.scenarios import Constraints, Scenario, make_scenario

__all__ = ["ACTION_FORMATS", "Observation", "ParticleSimulator"]


@dataclass
class Observation:
    """What the agents and the safety layer see, each ``[B, N, …]``.

    ``observation`` is one array, or one per group (group → ``[B, n_g, O_g]``) for a
    scenario whose groups observe different things. ``constraints`` is ``None`` when they were not asked for
    (:meth:`ParticleSimulator.observe` with ``constraints=False``). ``cost`` ``[B, N]``
    is the scenario's safety cost (:meth:`.Scenario.cost`) of the state the last step
    reached, zero in a world that has not stepped since its reset. ``goal`` ``[B, N, D]``
    is each agent's own goal (:meth:`.Scenario.goals`), ``None`` where agents have none.
    """

    observation: np.ndarray | dict[str, np.ndarray]
    position: np.ndarray
    velocity: np.ndarray
    constraints: Constraints | None
    info: dict[str, np.ndarray]
    cost: np.ndarray
    goal: np.ndarray | None = None


class ParticleSimulator:
    """``num_envs`` episodes of one scenario, stepped together.

    Args:
        scenario: a scenario name (see :data:`~torchrl_safe_marl.envs.scenarios.SCENARIOS`)
            or a built :class:`Scenario`.
        num_envs: number of worlds ``B``.
        max_steps: episode length; an episode reaching it is truncated (mpe2's
            ``max_cycles``, 25 by default).
        seed: seed of the random initial states.
        action_format: ``"force"`` — a vector in ``[-1, 1]^A`` per agent, the force is
            ``accel · a``; ``"mpe"`` — mpe2's continuous ``2·D + 1`` vector in
            ``[0, 1]`` (no-op, −x, +x, −y, +y, …) whose force is
            ``accel · (a₂ − a₁, a₄ − a₃, …)``; agents that speak add their
            communication values in either format (:mod:`.action_layout`).
        **scenario_kwargs: parameters of the scenario (``n_agents``, …).
    """

    def __init__(
        self,
        scenario: str | Scenario = "navigation",
        num_envs: int = 1,
        max_steps: int = 25,
        seed: int | None = None,
        action_format: str = "force",
        **scenario_kwargs,
    ) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        self.scenario = make_scenario(scenario, **scenario_kwargs)
        self.action_layout = ActionLayout(self.scenario, action_format)
        self.num_envs = int(num_envs)
        self.max_steps = int(max_steps)
        self.action_format = action_format
        self.world = self.scenario.make_world(self.num_envs)
        if self.world.dim_c != self.scenario.dim_c:
            raise ValueError(
                f"scenario {self.scenario.name!r} has dim_c={self.scenario.dim_c}, "
                f"its world dim_c={self.world.dim_c}"
            )
        self.steps = np.zeros(self.num_envs, dtype=np.int64)  # [B] steps in the current episode
        self.rng = np.random.default_rng(seed)

    @property
    def n_agents(self) -> int:
        return self.scenario.n_agents

    @property
    def action_dim(self) -> int:
        """Size ``A`` of the joint action's last dim, the largest of any group."""
        return self.action_layout.dim

    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def get_state(self) -> dict[str, Any]:
        """The random generator and the episodes in progress, as numpy arrays and numbers.

        What :meth:`set_state` needs for these worlds to step on exactly as they would
        have: the generator's state (``bit_generator.state``), each world's step count,
        and every array and number the world and the scenario hold (positions,
        velocities, a formation's target shape, the UAVs' last distances, …), and those
        of the package's objects they hold. A scenario keeps its per-world state in
        such attributes.
        """
        return {
            "rng": self.rng.bit_generator.state,
            "steps": self.steps.copy(),
            "world": _fields(self.world),
            "scenario": _fields(self.scenario),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from what :meth:`get_state` returned (of a simulator of the same config)."""
        kind = state["rng"]["bit_generator"]
        if type(self.rng.bit_generator).__name__ != kind:
            self.rng = np.random.Generator(getattr(np.random, kind)())
        self.rng.bit_generator.state = state["rng"]
        self.steps[...] = state["steps"]
        _load_fields(self.world, state["world"])
        _load_fields(self.scenario, state["scenario"])
        self.world.state_changed()

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        """Start new episodes in the worlds ``env_ids`` (all when ``None``)."""
        env_ids = np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids)
        if env_ids.size:
            self.scenario.reset_world(self.world, env_ids, self.rng)
            self.world.comm[env_ids] = 0.0  # mpe2 resets state.c to zeros
            self.world.state_changed()
            self.steps[env_ids] = 0

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance every world by one step.

        Args:
            action: ``[B, N, A]`` actions, each group's in its first ``A_g`` entries
                (:mod:`.action_layout`); values outside the bounds are clipped.

        Returns:
            reward ``[B, N]``, terminated ``[B]``, truncated ``[B]``.

        Raises:
            ValueError: for a wrongly shaped action or one holding NaN.
        """
        action = np.asarray(action, dtype=np.float64)
        expected = (self.num_envs, self.n_agents, self.action_dim)
        if action.shape != expected:
            sizes = "" if self.action_layout.uniform else f" (groups: {self.action_layout.sizes})"
            raise ValueError(
                f"action has shape {action.shape}; expected [num_envs, n_agents, action_dim] "
                f"= {expected}{sizes}"
            )
        if not np.isfinite(action).all():
            raise ValueError("action holds NaN or inf values")
        movement, communication = self.action_layout.split(action)  # mpe2 SimpleEnv._set_action
        self.world.step(self.scenario.action_force(self.world, movement), communication)
        self.scenario.after_step(self.world)
        self.steps += 1
        reward = self.scenario.reward(self.world)
        terminated = self.scenario.terminated(self.world)
        truncated = (self.steps >= self.max_steps) & ~terminated
        return reward, terminated, truncated

    def observe(self, constraints: bool = True, copy: bool = True) -> Observation:
        """Observations, positions, constraints, cost and metrics of the current state.

        Args:
            constraints: compute the scenario's constraints (with their jacobians);
                ``False`` skips them, and :attr:`Observation.constraints` is ``None``.
            copy: positions and velocities as copies; ``False`` gives views of the
                world's state, valid until the next step or reset.
        """
        world, scenario = self.world, self.scenario
        computed = self.constraints() if constraints else None
        position, velocity = world.agent_pos, world.agent_vel
        cost = scenario.cost(world)
        goal = scenario.goals(world)
        if goal is not None and copy:
            goal = goal.copy()
        if not self.steps.all():
            cost = np.where(self.steps[:, None] > 0, cost, 0.0)
        return Observation(
            observation=scenario.observation(world),
            position=position.copy() if copy else position,
            velocity=velocity.copy() if copy else velocity,
            constraints=computed,
            info=scenario.info(world),
            cost=cost,
            goal=goal,
        )

    def constraints(self) -> Constraints:
        """The scenario's constraints of the current state, jacobians in the env's action."""
        constraints = self.scenario.constraints(self.world)
        if constraints.jacobian is not None:
            jacobian = self.action_layout.jacobian(constraints.jacobian)
            if jacobian is not constraints.jacobian:
                constraints = Constraints(
                    constraints.value, jacobian, constraints.partner, constraints.force_jacobian
                )
        return constraints


def _fields(obj: Any, seen: set[int] | None = None) -> dict[str, Any]:
    """The arrays and numbers among ``obj``'s attributes, copied, and those of the
    package's objects it holds (their attributes' dicts, recursively)."""
    seen = set() if seen is None else seen
    seen.add(id(obj))
    fields: dict[str, Any] = {}
    for name, value in getattr(obj, "__dict__", {}).items():
        if isinstance(value, np.ndarray) and value.dtype != object:
            fields[name] = value.copy()
        elif isinstance(value, bool | int | float | np.number):
            fields[name] = value.item() if isinstance(value, np.number) else value
        elif (
            type(value).__module__.startswith("torchrl_safe_marl.")
            and hasattr(value, "__dict__")
            and id(value) not in seen
        ):
            fields[name] = _fields(value, seen)
    return fields


def _load_fields(obj: Any, fields: dict[str, Any]) -> None:
    """Set what :func:`_fields` returned back on ``obj`` (arrays in place where they fit,
    so that views of them stay views)."""
    for name, value in fields.items():
        current = getattr(obj, name, None)
        if isinstance(value, dict):
            if current is not None:
                _load_fields(current, value)
        elif (
            isinstance(value, np.ndarray)
            and isinstance(current, np.ndarray)
            and current.shape == value.shape
            and current.dtype == value.dtype
            and current.flags.writeable
        ):
            current[...] = value
        elif isinstance(value, np.ndarray):
            if not (isinstance(current, np.ndarray) and np.array_equal(current, value)):
                setattr(obj, name, value.copy())
        elif current != value:  # numbers (set only where they differ: frozen dataclasses)
            setattr(obj, name, value)
