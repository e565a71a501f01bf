"""Observations made of the world's state and offsets from each agent, laid out once.

A full (not partial) particle-world observation is, for each agent ``i``, a row of
slots of ``D`` values, each a row of the world's state or that row minus ``p_i``::

    v_i, p_i, p_l − p_i for every landmark, p_j − p_i for every other agent, 0, …

:class:`ObservationLayout` holds that row as indices into the rows
``Q = [p_0 … p_{E−1}, v_0 … v_{E−1}, 0]`` of the world, chosen when the scenario is
built, and evaluates it for every world and agent at once, in the env's float32. How
it does so depends on the size, because numpy's costs do:

* small (``B·N·O`` below :data:`IN_PLACE_MIN_SIZE`): two gathers of ``Q`` in the
  world's batch-last layout (numpy's loops run along the ``B`` worlds), one
  subtraction and one transposing conversion to ``[B, N, O]``: at ``N = 3`` each numpy
  call costs more than its arithmetic, and this makes the fewest;
* large (many agents): each block of slots is written straight into the float32
  result one coordinate at a time. That skips float64 temporaries as large as the
  observation and broadcast differences whose innermost loop runs over the two or
  three coordinates (at ``N = 50``, ``B = 256``, a third of the observation's time).

The values are the same to the bit either way: ``q_a − q_b`` in float64, rounded once
to float32 (``x − 0 = x``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchrl_safe_marl.envs.world import World, as_slice

IN_PLACE_MIN_SIZE = 2**17  # elements of the result from which blocks are written in place


def zero_row(n_entities: int) -> int:
    """The row of zeros in ``Q = [p_0 … p_{E−1}, v_0 … v_{E−1}, 0]``: its last."""
    return 2 * n_entities


@dataclass(frozen=True)
class _Block:
    """Slots ``start .. start + k`` of every agent: the positions or velocities of
    ``entities`` ``[N, k]`` (minus ``p_i`` where ``relative``), or zeros."""

    start: int
    kind: str
    entities: np.ndarray
    relative: bool
    shared: bool  # every agent's slots hold the same entities

    @property
    def stop(self) -> int:
        return self.start + self.entities.shape[1]

    def q_rows(self, n_entities: int) -> np.ndarray:
        """The block's rows of ``Q = [p_0 … p_{E−1}, v_0 … v_{E−1}, 0]``, ``[N, k]``."""
        if self.kind == "zero":
            return np.full_like(self.entities, zero_row(n_entities))
        return self.entities + (n_entities if self.kind == "velocity" else 0)

    def subtracted_rows(self, n_entities: int) -> np.ndarray:
        """The rows of ``Q`` each slot subtracts, ``[N, k]``: ``p_i``, or the zero row."""
        own = np.arange(self.entities.shape[0])[:, None] if self.relative else zero_row(n_entities)
        return np.broadcast_to(own, self.entities.shape)


class ObservationLayout:
    """The slots of a full observation, as rows of the world's state.

    Args:
        n_agents: agents ``N`` (the world's first ``N`` entities).
        n_entities: entities ``E`` of the world.
        dim_p: coordinates ``D`` per slot.

    Blocks are appended in the observation's order; each entity index array is
    ``[N, k]`` (a row per agent) or ``[k]`` (the same for every agent).

    Examples:
        >>> from torchrl_safe_marl.envs.world import EntitySpec
        >>> world = World(num_envs=1, n_agents=2, entities=EntitySpec.build(
        ...     [0.1] * 3, [True, True, False], [True] * 3))
        >>> world.pos[0] = [[0.0, 0.0], [1.0, 2.0], [5.0, 5.0]]
        >>> layout = ObservationLayout(n_agents=2, n_entities=3, dim_p=2)
        >>> layout.positions(np.arange(2)[:, None]).positions([2], relative=True)
        ObservationLayout(slots=2)
        >>> layout.evaluate(world)
        array([[[0., 0., 5., 5.],
                [1., 2., 4., 3.]]], dtype=float32)
    """

    def __init__(self, n_agents: int, n_entities: int, dim_p: int) -> None:
        self.n_agents, self.n_entities, self.dim_p = n_agents, n_entities, dim_p
        self._blocks: list[_Block] = []
        self.n_slots = 0
        # the small path's rows of Q, [N·S] each (made from the blocks by _append)
        self._gather = self._subtract = np.zeros(0, dtype=np.intp)

    def __repr__(self) -> str:
        return f"ObservationLayout(slots={self.n_slots})"

    @property
    def size(self) -> int:
        """Values per agent, ``O = S·D``."""
        return self.n_slots * self.dim_p

    def positions(self, entities: np.ndarray | list, relative: bool = False) -> ObservationLayout:
        """Append slots holding the entities' positions (``p_e − p_i`` where ``relative``)."""
        return self._append("position", np.asarray(entities), relative)

    def velocities(self, entities: np.ndarray | list) -> ObservationLayout:
        """Append slots holding the entities' velocities."""
        return self._append("velocity", np.asarray(entities), relative=False)

    def zeros(self, n_slots: int) -> ObservationLayout:
        """Append ``n_slots`` slots of zeros (silent communication channels)."""
        return self._append("zero", np.zeros(n_slots, dtype=np.intp), relative=False)

    def _append(self, kind: str, entities: np.ndarray, relative: bool) -> ObservationLayout:
        n_agents = self.n_agents
        shared = entities.ndim == 1
        if shared:
            entities = np.broadcast_to(entities, (n_agents, entities.shape[-1]))
        if entities.ndim != 2 or entities.shape[0] != n_agents:
            raise ValueError(
                f"a block's entities must be [N={n_agents}, k] or [k], got {entities.shape}"
            )
        block = _Block(self.n_slots, kind, entities.copy(), relative, shared)
        self._blocks.append(block)
        self.n_slots = block.stop
        n_entities = self.n_entities
        self._gather, self._subtract = (
            np.concatenate([rows(block, n_entities) for block in self._blocks], 1).reshape(-1)
            for rows in (_Block.q_rows, _Block.subtracted_rows)
        )
        return self

    def evaluate(self, world: World) -> np.ndarray:
        """The observation of every agent of every world, float32 ``[B, N, O]``."""
        if world.num_envs * self.n_agents * self.size < IN_PLACE_MIN_SIZE:
            return self._gathered(world)
        return self._in_place(world)

    def _gathered(self, world: World) -> np.ndarray:
        num_envs, dim_p = world.num_envs, self.dim_p
        batch_last = [world.pos.transpose(1, 2, 0), world.vel.transpose(1, 2, 0)]  # [E, D, B]
        q = np.concatenate([*batch_last, np.zeros((1, dim_p, num_envs))])  # [2E + 1, D, B]
        values = np.take(q, self._gather, axis=0)  # [N·S, D, B]
        values -= np.take(q, self._subtract, axis=0)
        values = values.reshape(self.n_agents, self.size, num_envs).transpose(2, 0, 1)
        return np.ascontiguousarray(values, dtype=np.float32)

    def _in_place(self, world: World) -> np.ndarray:
        num_envs, n_agents, dim_p = world.num_envs, self.n_agents, self.dim_p
        out = np.empty((num_envs, n_agents, self.size), dtype=np.float32)
        slots = out.reshape(num_envs, n_agents, self.n_slots, dim_p)
        for block in self._blocks:
            if block.kind == "zero":
                slots[:, :, block.start : block.stop] = 0.0
        moving = [block for block in self._blocks if block.kind != "zero"]
        for d in range(dim_p):
            # one coordinate of the state, [B, E] each (separate arrays: measured faster
            # than one [B, 2E + 1] of both)
            state = {"position": np.ascontiguousarray(world.pos[..., d])}
            if any(block.kind == "velocity" for block in moving):
                state["velocity"] = np.ascontiguousarray(world.vel[..., d])
            own = state["position"][:, :n_agents, None]  # [B, N, 1]
            for block in moving:
                source, target = state[block.kind], slots[:, :, block.start : block.stop, d]
                if block.shared:
                    values = source[:, None, as_slice(block.entities[0])]  # [B, 1, k]
                else:
                    values = np.take(source, block.entities.reshape(-1), axis=1)
                    values = values.reshape(num_envs, n_agents, -1)
                if block.relative:
                    np.subtract(values, own, out=target)
                else:
                    target[...] = values
        return out
