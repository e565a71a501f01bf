"""Where each agent's movement and communication lie in the joint action of a step.

A step takes one joint action ``[B, N, A]``, ``A`` the largest action of any group:
the agents of group ``g`` use its first ``A_g`` entries (the others are ignored),

* first the movement part, if the group moves: in ``action_format="force"`` the
  scenario's own action in ``[-1, 1]^A`` (the force is ``accel · a`` by default), in
  ``"mpe"`` mpe2's continuous ``2·D + 1`` vector in ``[0, 1]`` (no-op, −x, +x, −y, +y,
  …) whose force is ``accel · (a₂ − a₁, a₄ − a₃, …)``; none for an agent that
  cannot move (mpe2's speaker);
* then, if the group speaks, ``dim_c`` communication values in ``[0, 1]`` in either
  format, which become the agent's communication state as they are (mpe2 copies its
  continuous communication action into ``state.c``).

So mpe2's continuous action of every agent is its ``"mpe"`` action entry for entry.
A scenario whose agents all move and none speaks has one layout for every agent:
the joint action is then the plain ``[B, N, A]`` of before, handled without the
per-group bookkeeping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchrl_safe_marl.envs.scenarios import Scenario

ACTION_FORMATS = ("force", "mpe")
COMMUNICATION_BOUNDS = (0.0, 1.0)  # mpe2's continuous communication action


@dataclass(frozen=True)
class GroupLayout:
    """The action of one group's agents: ``movement`` entries, then ``communication``.

    ``low`` and ``high`` are the bounds of each entry, ``[A_g]``.
    """

    movement: int
    communication: int
    low: np.ndarray
    high: np.ndarray

    @property
    def size(self) -> int:
        """``A_g``, the entries of the joint action the group's agents use."""
        return self.movement + self.communication


class ActionLayout:
    """The joint action's layout for a scenario in one action format.

    Args:
        scenario: the scenario, with its groups and :meth:`.Scenario.group_actions`.
        action_format: ``"force"`` or ``"mpe"`` (see the module docstring).

    Raises:
        ValueError: for an unknown format, ``"mpe"`` on a scenario whose movement is
            not a force, or a group that neither moves nor speaks.
    """

    def __init__(self, scenario: Scenario, action_format: str) -> None:
        if action_format not in ACTION_FORMATS:
            raise ValueError(f"unknown action_format {action_format!r}; known: {ACTION_FORMATS}")
        self.action_format = action_format
        self.groups = scenario.groups()
        self.n_agents = scenario.n_agents
        actions = scenario.group_actions()
        if set(actions) != set(self.groups):
            raise ValueError(
                f"scenario {scenario.name!r}: group_actions() names {sorted(actions)}, "
                f"its groups are {sorted(self.groups)}"
            )
        moving = [group for group in self.groups if actions[group].moves]
        if action_format == "mpe" and moving and scenario.action_dim != scenario.dim_p:
            raise ValueError(
                f"action_format='mpe' needs a force action; scenario {scenario.name!r} "
                f"has its own {scenario.action_dim}-dim action"
            )
        if action_format == "mpe":
            movement, movement_bounds = 2 * scenario.dim_p + 1, (0.0, 1.0)
        else:
            movement, movement_bounds = scenario.action_dim, (-1.0, 1.0)
        self.movement_dim = scenario.action_dim  # the force map's input, [B, N, M]
        self.movement_bounds = movement_bounds
        self.dim_c = scenario.dim_c
        self.layouts: dict[str, GroupLayout] = {}
        for group in self.groups:
            moves, speaks = actions[group].moves, actions[group].speaks
            if not (moves or speaks):
                raise ValueError(
                    f"scenario {scenario.name!r}: group {group!r} neither moves nor speaks"
                )
            n_move, n_say = movement if moves else 0, scenario.dim_c if speaks else 0
            low = np.r_[
                np.full(n_move, movement_bounds[0]), np.full(n_say, COMMUNICATION_BOUNDS[0])
            ]
            high = np.r_[
                np.full(n_move, movement_bounds[1]), np.full(n_say, COMMUNICATION_BOUNDS[1])
            ]
            self.layouts[group] = GroupLayout(n_move, n_say, low, high)
        self.dim = max(layout.size for layout in self.layouts.values())
        # every agent moves and none speaks: one layout, scalar bounds
        self.uniform = all(actions[g].moves and not actions[g].speaks for g in self.groups)
        self.speaks = any(layout.communication for layout in self.layouts.values())
        self.low, self.high = self._agent_bounds()

    @property
    def sizes(self) -> dict[str, int]:
        """Each group's action size ``A_g``."""
        return {group: layout.size for group, layout in self.layouts.items()}

    def _agent_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of every agent's entries of the joint action, ``[N, A]`` (0 beyond ``A_g``)."""
        low, high = np.zeros((self.n_agents, self.dim)), np.zeros((self.n_agents, self.dim))
        for group, agents in self.groups.items():
            layout = self.layouts[group]
            low[agents, : layout.size] = layout.low
            high[agents, : layout.size] = layout.high
        return low, high

    def split(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The movement ``[B, N, M]`` (the scenario's force action) and communication
        ``[B, N, dim_c]`` (``None`` where nobody speaks) of a joint action, clipped to
        its bounds."""
        mpe = self.action_format == "mpe"
        if self.uniform:
            action = np.clip(action, *self.movement_bounds)
            return (action[..., 2::2] - action[..., 1::2] if mpe else action), None
        action = np.clip(action, self.low, self.high)
        movement = np.zeros((*action.shape[:2], self.movement_dim))
        communication = np.zeros((*action.shape[:2], self.dim_c)) if self.speaks else None
        for group, agents in self.groups.items():
            layout = self.layouts[group]
            if layout.movement:
                part = action[:, agents, : layout.movement]
                movement[:, agents] = part[..., 2::2] - part[..., 1::2] if mpe else part
            if layout.communication:
                communication[:, agents] = action[:, agents, layout.movement : layout.size]
        return movement, communication

    def jacobian(self, movement_jacobian: np.ndarray) -> np.ndarray:
        """``∂c/∂a`` in the joint action, ``[B, N, K, A]``, from ``∂c/∂u`` in the movement
        ``[B, N, K, M]``: zero on communication entries and for agents that do not move."""
        mpe = self.action_format == "mpe"
        if self.uniform and not mpe:
            return movement_jacobian
        # ∂u/∂a for u_d = a_{2d+2} − a_{2d+1} in mpe's 2·D+1 action
        jacobian = np.zeros((*movement_jacobian.shape[:-1], self.dim))
        for group, agents in self.groups.items():
            layout = self.layouts[group]
            if not layout.movement:
                continue
            rows = movement_jacobian[:, agents]
            if mpe:
                jacobian[:, agents, :, 2 : layout.movement : 2] = rows
                jacobian[:, agents, :, 1 : layout.movement : 2] = -rows
            else:
                jacobian[:, agents, :, : layout.movement] = rows
        return jacobian
