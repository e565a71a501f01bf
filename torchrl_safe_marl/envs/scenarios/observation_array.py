"""An observation's parts laid side by side in one float32 ``[B, N, O]`` array.

A particle-world observation is a row of parts per agent: its own state, then the
offsets ``p_e − p_i`` to landmarks, to the other agents, to obstacles …
:func:`observation_array` lays them out in the env's float32. How it does so depends
on the size, because numpy's costs do:

* small (``B·N·O`` below :data:`DIRECT_WRITE_MIN_SIZE`): every part is computed, then
  one ``np.concatenate`` converts and lays them out; each numpy call costs more than
  its arithmetic, and this makes the fewest;
* large (many agents): every part is written straight into the float32 result, the
  offsets one coordinate at a time. Broadcast differences with the ``D`` coordinates
  innermost run numpy's inner loop over two or three values, and their float64
  temporaries are as large as the observation; this skips both (at ``N = 50``,
  ``B = 256``, a third of the time).

The values are the same to the bit either way: ``p_e − p_i`` in float64, rounded once
to float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DIRECT_WRITE_MIN_SIZE = 2**18  # elements of the result from which parts are written in place


@dataclass(frozen=True)
class Offsets:
    """``p_e − p_i`` from each agent ``i`` to the entities in its slots, ``[B, N, S·D]``.

    Args:
        entity_pos: ``[B, M, D]``.
        agent_pos: ``[B, N, D]``.
        columns: the entity in each agent's slots, ``[N, S]`` (e.g.
            :func:`.base.other_agents`); ``None``: every entity, in order (``S = M``).
    """

    entity_pos: np.ndarray
    agent_pos: np.ndarray
    columns: np.ndarray | None = None

    @property
    def n_slots(self) -> int:
        return self.entity_pos.shape[1] if self.columns is None else self.columns.shape[1]

    @property
    def width(self) -> int:
        """Entries per agent, ``S·D``."""
        return self.n_slots * self.agent_pos.shape[-1]

    def _slot_positions(self, entity_pos: np.ndarray) -> np.ndarray:
        """``entity_pos`` ``[B, M, …]`` as each agent's slots, ``[B, N or 1, S, …]``."""
        if self.columns is None:
            return entity_pos[:, None]
        num_envs, (n_agents, n_slots) = entity_pos.shape[0], self.columns.shape
        gathered = np.take(entity_pos, self.columns.reshape(-1), axis=1)
        return gathered.reshape(num_envs, n_agents, n_slots, *entity_pos.shape[2:])

    def compute(self) -> np.ndarray:
        """The offsets as a new float64 array ``[B, N, S·D]``."""
        offsets = self._slot_positions(self.entity_pos) - self.agent_pos[:, :, None]
        return offsets.reshape(*self.agent_pos.shape[:2], self.width)

    def write(self, out: np.ndarray) -> None:
        """Write the offsets into ``out`` ``[B, N, S·D]`` (any dtype and strides), one
        coordinate at a time."""
        num_envs, n_agents, dim_p = self.agent_pos.shape
        slots = out.reshape(num_envs, n_agents, self.n_slots, dim_p)
        for d in range(dim_p):
            entity = self._slot_positions(np.ascontiguousarray(self.entity_pos[..., d]))
            agent = np.ascontiguousarray(self.agent_pos[..., d])[:, :, None]
            np.subtract(entity, agent, out=slots[..., d])


Part = np.ndarray | Offsets  # an array [B, N, k], or offsets computed where they go


def observation_array(parts: list[Part]) -> np.ndarray:
    """The parts side by side along the last axis, float32 ``[B, N, O]``.

    Examples:
        >>> pos = np.array([[[0.0, 0.0], [1.0, 2.0]]])  # [B=1, N=2, D=2]
        >>> observation_array([pos, Offsets(pos, pos, np.array([[1], [0]]))])
        array([[[ 0.,  0.,  1.,  2.],
                [ 1.,  2., -1., -2.]]], dtype=float32)
    """
    widths = [part.width if isinstance(part, Offsets) else part.shape[-1] for part in parts]
    first = parts[0]
    num_envs, n_agents = (first.agent_pos if isinstance(first, Offsets) else first).shape[:2]
    if num_envs * n_agents * sum(widths) < DIRECT_WRITE_MIN_SIZE:
        arrays = [part.compute() if isinstance(part, Offsets) else part for part in parts]
        return np.concatenate(arrays, axis=-1, dtype=np.float32)
    out = np.empty((num_envs, n_agents, sum(widths)), dtype=np.float32)
    start = 0
    for part, width in zip(parts, widths):
        view = out[..., start : start + width]
        if isinstance(part, Offsets):
            part.write(view)
        else:
            view[...] = part
        start += width
    return out
