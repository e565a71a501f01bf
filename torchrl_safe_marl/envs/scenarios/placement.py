"""Initial positions that keep entities apart, so that episodes start safe.

mpe2 draws every position independently (``np_random.uniform(-1, +1, dim_p)``), so an
episode may start with agents inside each other or inside an obstacle: the contact
force then throws them apart and the first constraint values are violations that no
action caused. The scenarios here draw the same uniform positions but redraw those
that land too close to an entity already placed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def place_apart(
    rng: np.random.Generator,
    num_envs: int,
    count: int,
    low: float | Sequence[float],
    high: float | Sequence[float],
    dim_p: int,
    min_distance: float,
    avoid: np.ndarray | None = None,
    max_tries: int = 100,
) -> np.ndarray:
    """Uniform positions in the box ``[low, high]``, at least ``min_distance`` apart.

    Entities are placed one after the other; a draw closer than ``min_distance`` to
    an entity placed before it (or to one of ``avoid``) is redrawn, in the worlds
    where it is, up to ``max_tries`` times. A draw still too close after that is
    kept: a crowded box gets the best effort instead of an endless loop.

    Args:
        rng: the random generator (the only source of randomness).
        num_envs: number of worlds ``b`` to draw for.
        count: entities to place in each world.
        low: lower corner of the box, a scalar, ``[D]``, or each entity's own
            ``[b, count, D]``.
        high: upper corner of the box, a scalar, ``[D]`` or ``[b, count, D]``.
        dim_p: position dimension ``D``.
        min_distance: least distance between centres.
        avoid: positions ``[b, F, D]`` already taken.

    Returns:
        Positions ``[b, count, D]``.
    """
    per_entity = np.ndim(low) == 3 or np.ndim(high) == 3
    shape = (num_envs, count, dim_p) if per_entity else (dim_p,)
    low = np.broadcast_to(np.asarray(low, dtype=np.float64), shape)
    high = np.broadcast_to(np.asarray(high, dtype=np.float64), shape)
    taken = 0 if avoid is None else np.shape(avoid)[1]
    placed = np.empty((num_envs, taken + count, dim_p))  # [b, F + count, D], filled in order
    placed[:, :taken] = 0.0 if avoid is None else avoid
    for entity in range(count):
        box_low, box_high = (low[:, entity], high[:, entity]) if per_entity else (low, high)
        pos = rng.uniform(box_low, box_high, (num_envs, dim_p))  # [b, D]
        before = placed[:, : taken + entity]
        for _ in range(max_tries):
            too_close = (np.linalg.norm(before - pos[:, None], axis=-1) < min_distance).any(-1)
            if not too_close.any():
                break
            redrawn = (box_low[too_close], box_high[too_close]) if per_entity else (low, high)
            pos[too_close] = rng.uniform(*redrawn, (int(too_close.sum()), dim_p))
        placed[:, taken + entity] = pos
    return placed[:, taken:]
