"""The interface every scenario implements.

A scenario describes one task over a batched :class:`~torchrl_safe_marl.envs.world.World`:
which entities exist, how episodes start, what each agent observes, its reward, its
safety constraints, its safety cost and the per-step metrics. All methods work on the
whole batch of ``B`` worlds at once and return arrays whose leading dims are ``[B, N]``.

A scenario's groups (:meth:`Scenario.groups`) may differ in what their agents observe
and do: :meth:`Scenario.observation` then returns one array per group, and
:meth:`Scenario.group_actions` says which groups move and which speak on the world's
communication channel (``dim_c`` values, mpe2's ``world.dim_c``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from torchrl_safe_marl.envs.actuators import Actuator
from torchrl_safe_marl.envs.world import EntitySpec, World


@dataclass(frozen=True)
class GroupActions:
    """What the agents of a group do with their action.

    Args:
        moves: the agents move: their action starts with the movement part (the
            scenario's own action, or mpe2's ``2·D + 1`` vector); ``False`` for
            agents that cannot move (mpe2's ``movable = False``, the speaker).
        speaks: the agents speak: their action ends with ``dim_c`` communication
            values, which the world keeps as their communication state for the others
            to observe (mpe2's ``silent = False``).
    """

    moves: bool = True
    speaks: bool = False


@dataclass
class Constraints:
    """Per-agent safety constraints ``c_k(s) ≤ 0`` (safe iff every value is ≤ 0).

    Args:
        value: constraint values ``[B, N, K]``.
        jacobian: first-order jacobian ``∂c_k(s')/∂a_i`` of the next value in the
            agent's own action, ``[B, N, K, A]``; ``None`` where the scenario has no
            analytic model (a learned model is then needed).
        partner: index of the other agent a constraint couples to (pairwise distance),
            ``-1`` for obstacles and boundaries, ``[B, N, K]``. The partner's
            jacobian is the negated row (pair distances are antisymmetric).
        force_jacobian: ``∂c_k(s')/∂F_i`` ``[B, N, K, D]``, the sensitivity to the
            agent's control force, for scenarios whose force is not linear in the
            action (:meth:`Scenario.actuator` then maps actions to forces); ``None``
            otherwise.
    """

    value: np.ndarray
    jacobian: np.ndarray | None
    partner: np.ndarray
    force_jacobian: np.ndarray | None = None

    @classmethod
    def cat(cls, *terms: Constraints) -> Constraints:
        """The constraints of ``terms`` side by side along ``K``, in the order given.

        Values and partners ``[B, N, K_i]``, jacobians ``[B, N, K_i, A]`` and force
        jacobians ``[B, N, K_i, D]`` are joined on their ``K`` axis. A jacobian (or force
        jacobian) is ``None`` in the result where it is ``None`` in every term.

        Raises:
            ValueError: for no terms, for a jacobian that some terms have and others
                do not, or for arrays whose shapes differ elsewhere than in ``K``
                (naming the shapes).

        Examples:
            >>> agents = Constraints(np.zeros((2, 3, 2)), None, np.zeros((2, 3, 2), int))
            >>> floor = Constraints(np.ones((2, 3, 1)), None, np.full((2, 3, 1), -1))
            >>> joined = Constraints.cat(agents, floor)
            >>> joined.value.shape, joined.jacobian, joined.partner[0, 0].tolist()
            ((2, 3, 3), None, [0, 0, -1])
        """
        if not terms:
            raise ValueError("Constraints.cat needs at least one term")
        if len(terms) == 1:
            return terms[0]

        def joined(field: str, ndim: int) -> np.ndarray | None:
            parts = [getattr(term, field) for term in terms]
            present = [part is not None for part in parts]
            if not any(present):
                return None
            if not all(present):
                raise ValueError(
                    f"Constraints.cat: {field} is None in some terms only "
                    f"(present: {present}); give it in all terms or in none"
                )
            shapes = [np.shape(part) for part in parts]
            rest = {shape[:2] + shape[3:] for shape in shapes}  # all but K
            if any(len(shape) != ndim for shape in shapes) or len(rest) > 1:
                raise ValueError(
                    f"Constraints.cat: the {field} shapes {shapes} do not join along K "
                    f"(axis 2 of [B, N, K{', A' if ndim == 4 else ''}])"
                )
            return np.concatenate(parts, axis=2)

        return cls(
            value=joined("value", 3),
            jacobian=joined("jacobian", 4),
            partner=joined("partner", 3),
            force_jacobian=joined("force_jacobian", 4),
        )


class Scenario(ABC):
    """Base class of the particle-world tasks.

    Subclasses set :attr:`name`, build the world in :meth:`make_world`, and
    implement :meth:`reset_world`, :meth:`observation`, :meth:`reward`,
    :meth:`constraints`, :meth:`collisions` and :meth:`info`; one with boundaries or a
    ground overrides :meth:`cost` to add their violations.

    Args:
        n_agents: number of controlled agents ``N``.

    The movement action of every agent is a vector in ``[-1, 1]^A``; by default
    ``A = D`` and the control force is ``accel · a`` (mpe2's sensitivity 5). By
    default every agent moves and none speaks (``dim_c = 0``).
    """

    name: ClassVar[str]
    dim_p: ClassVar[int] = 2
    dim_c: ClassVar[int] = 0
    accel: float = 5.0

    def __init__(self, n_agents: int = 3) -> None:
        if int(n_agents) < 1:
            raise ValueError(f"n_agents must be at least 1, got {n_agents}")
        self.n_agents = int(n_agents)

    # ---- structure ---------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        """Size ``A`` of a moving agent's movement action."""
        return self.dim_p

    def groups(self) -> dict[str, slice]:
        """Agent groups (name → slice of agent indices), in agent order."""
        return {"agents": slice(0, self.n_agents)}

    def group_actions(self) -> dict[str, GroupActions]:
        """What each group's agents do (:class:`GroupActions`), by default move only."""
        return dict.fromkeys(self.groups(), GroupActions())

    @abstractmethod
    def make_world(self, num_envs: int) -> World:
        """Create the batched world (entity properties; state is set by reset)."""

    @abstractmethod
    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        """Draw a new initial state for the worlds ``env_ids`` only."""

    # ---- dynamics ------------------------------------------------------------------
    def action_force(self, world: World, action: np.ndarray) -> np.ndarray:
        """Control force ``[B, N, D]`` for actions ``[B, N, A]`` in ``[-1, 1]``."""
        return self.accel * action

    def force_gain(self, world: World) -> float | np.ndarray | None:
        """The gain ``g`` of a force ``F = g·a`` (a scalar or per agent ``[N]``).

        ``None`` where the force is not a multiple of the action; a subclass whose
        :meth:`action_force` is not ``g·a`` overrides this (and, for another linear
        force, :meth:`force_jacobian`).
        """
        return self.accel

    def force_jacobian(self, world: World) -> np.ndarray | None:
        """``∂force/∂action`` ``[B, N, D, A]``, or ``None`` if the force is not linear."""
        gain = self.force_gain(world)
        if gain is None:
            return None
        jacobian = np.asarray(gain)[..., None, None] * np.eye(self.dim_p, self.action_dim)
        return np.broadcast_to(jacobian, (world.num_envs, self.n_agents, *jacobian.shape[-2:]))

    def actuator(self) -> Actuator | None:
        """The torch twin of :meth:`action_force` where the force is not linear in the
        action and the constraints publish ``force_jacobian`` (``None`` otherwise)."""
        return None

    def after_step(self, world: World) -> None:  # noqa: B027 - optional hook
        """Hook run after each physics step, before observation and reward."""

    # ---- per-step outputs ------------------------------------------------------------
    @abstractmethod
    def observation(self, world: World) -> np.ndarray | dict[str, np.ndarray]:
        """Local observation of each agent, ``[B, N, O]``.

        A scenario whose groups observe different things returns one array per group
        instead, group name → ``[B, n_g, O_g]``, for every group of :meth:`groups`.
        """

    @abstractmethod
    def reward(self, world: World) -> np.ndarray:
        """Reward of each agent for the last step, ``[B, N]``."""

    @abstractmethod
    def constraints(self, world: World) -> Constraints:
        """Safety constraint values (and their analytic jacobian where known)."""

    @abstractmethod
    def collisions(self, world: World) -> np.ndarray:
        """Number of entities each agent overlaps that it must not, ``[B, N]``.

        The ``collisions`` metric of :meth:`info` and the collision part of
        :meth:`cost`; memoised on the world, so that both share one computation.
        """

    def cost(self, world: World) -> np.ndarray:
        """Safety cost of each agent in the current state, ``[B, N]``.

        By default the number of collisions the agent is in (:meth:`collisions`); a
        scenario with boundaries or a ground adds its violations. Unlike the reward,
        it does not depend on any penalty weight: it counts what a safe policy avoids.
        """
        return self.collisions(world).astype(np.float64)

    @abstractmethod
    def info(self, world: World) -> dict[str, np.ndarray]:
        """Per-step metrics, each ``[B, N]`` (e.g. collisions, distance, success)."""

    def terminated(self, world: World) -> np.ndarray:
        """Whether each episode has ended by the task's own rule, ``[B]`` bool."""
        return np.zeros(world.num_envs, dtype=bool)

    def goals(self, world: World) -> np.ndarray | None:
        """Each agent's own goal position, ``[B, N, D]``, or ``None`` for a scenario
        whose agents have none of their own (landmarks to share, a game).

        The env publishes it as ``(group, "goal")`` beside ``position`` and
        ``velocity``: what scripted controllers, ORCA and the plots read, whatever
        the observation holds.
        """
        return None

    # ---- rendering -------------------------------------------------------------------
    def entity_colors(self, world: World) -> np.ndarray:
        """RGB colour in ``[0, 1]`` of each entity, ``[E, 3]`` (for rendering)."""
        colors = np.tile(np.array([0.25, 0.25, 0.25]), (world.n_entities, 1))
        colors[: self.n_agents] = (0.35, 0.35, 0.85)
        return colors

    def extra_repr(self) -> str:
        return f"n_agents={self.n_agents}"


@dataclass(frozen=True)
class Teams:
    """Agent order of mpe2's games, a part of the scenarios with two teams: the
    ``n_adversaries`` adversaries, then the ``n_good`` good agents.

    Examples:
        >>> teams = Teams(n_adversaries=2, n_good=1)
        >>> teams.adversaries, teams.good_agents, teams.is_adversary.tolist()
        (slice(0, 2, None), slice(2, 3, None), [True, True, False])
    """

    n_adversaries: int
    n_good: int

    @property
    def n_agents(self) -> int:
        return self.n_adversaries + self.n_good

    @property
    def adversaries(self) -> slice:
        """Agent indices of the adversaries."""
        return slice(0, self.n_adversaries)

    @property
    def good_agents(self) -> slice:
        """Agent indices of the good agents."""
        return slice(self.n_adversaries, self.n_agents)

    @property
    def is_adversary(self) -> np.ndarray:
        """Whether each agent is an adversary, ``[N]`` bool."""
        return np.arange(self.n_agents) < self.n_adversaries

    @property
    def team_mates(self) -> np.ndarray:
        """Whether agents ``i`` and ``j`` are of one team, ``[N, N]`` bool."""
        is_adversary = self.is_adversary
        return is_adversary[:, None] == is_adversary[None, :]


def part_attribute(part: str, name: str) -> property:
    """A read-only attribute of a scenario that is ``name`` of the part it holds as
    ``part``: what the package reads of a scenario (``scenario.n_obstacles``) stays
    where it was while the part holds it.

    Examples:
        >>> class Holder:
        ...     teams = Teams(2, 1)
        ...     n_good = part_attribute("teams", "n_good")
        >>> Holder().n_good
        1
    """

    def get(scenario: object) -> object:
        return getattr(getattr(scenario, part), name)

    return property(get, doc=f"``{part}.{name}`` (the part's).")


def non_negative(name: str, value: float) -> float:
    """``value`` as a float, checked to be ``≥ 0`` (a penalty weight).

    Raises:
        ValueError: naming the parameter ``name``, for a negative value.
    """
    value = float(value)
    if not value >= 0.0:
        raise ValueError(f"{name} must be non-negative, got {value}")
    return value


def positive(name: str, value: float | None, allow_none: bool = False) -> float | None:
    """``value`` as a positive finite float (``None`` kept where ``allow_none``): an arena
    density, a distance.

    Raises:
        ValueError: naming the parameter ``name`` and the value, in one line.

    Examples:
        >>> positive("density", "0.5")
        0.5
        >>> positive("density", 0)
        Traceback (most recent call last):
        ...
        ValueError: density must be a positive number, got 0
    """
    if value is None and allow_none:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return number


def every_agent(values: np.ndarray, n_agents: int) -> np.ndarray:
    """A value per world ``[B]`` as every agent's, a new float64 ``[B, N]``.

    A metric of the whole world (coverage, success) in :meth:`Scenario.info`. A new
    array rather than ``np.broadcast_to``'s view: the env converts it next, and
    numpy copies a view with a zero stride several times slower.

    Examples:
        >>> every_agent(np.array([True, False]), 2)
        array([[1., 1.],
               [0., 0.]])
    """
    return np.repeat(np.asarray(values, dtype=np.float64)[:, None], n_agents, axis=1)


def other_agents(n_agents: int) -> np.ndarray:
    """Indices of the other agents of each agent, in agent order, ``[N, N−1]``.

    Row ``i`` is ``0 .. i−1, i+1 .. N−1`` (mpe2's order of the other agents in an
    observation).
    """
    not_self = ~np.eye(n_agents, dtype=bool)  # [N, N]
    return np.nonzero(not_self)[1].reshape(n_agents, n_agents - 1)


def entity_layout(
    n_agents: int,
    agent_size: float | np.ndarray,
    n_marks: int = 0,
    mark_size: float = 0.05,
    n_obstacles: int = 0,
    obstacle_size: float = 0.05,
    agent_max_speed: float | np.ndarray = np.inf,
) -> EntitySpec:
    """Entities in the order every scenario uses: agents, marks, obstacles.

    * ``N`` agents: movable and colliding, entities ``0 .. N−1``;
    * ``n_marks`` marks (landmarks, targets): static and not colliding, next;
    * ``n_obstacles`` obstacles: static and colliding, last.

    Args:
        n_agents: number of agents ``N``.
        agent_size: agent radius, one for all or ``[N]``.
        n_marks: number of marks.
        mark_size: mark radius (mpe2's ``Entity.size`` default, 0.05).
        n_obstacles: number of obstacles.
        obstacle_size: obstacle radius.
        agent_max_speed: agents' speed limit, one for all or ``[N]`` (``inf``: none).
    """
    kind = np.repeat([0, 1, 2], [n_agents, n_marks, n_obstacles])  # [E] agent, mark, obstacle
    sizes = np.concatenate(
        [
            np.broadcast_to(np.asarray(agent_size, dtype=np.float64), (n_agents,)),
            np.full(n_marks, mark_size),
            np.full(n_obstacles, obstacle_size),
        ]
    )
    max_speed = np.full(len(kind), np.inf)
    max_speed[:n_agents] = agent_max_speed
    return EntitySpec.build(sizes, movable=kind == 0, collide=kind != 1, max_speed=max_speed)
