"""Reward terms shared by several scenarios."""

from __future__ import annotations

import numpy as np


def boundary_penalty(pos: np.ndarray, half_width: float = 1.0) -> np.ndarray:
    """mpe2's penalty for leaving the arena, summed over the axes, ``[...]``.

    ``bound`` of ``mpe2/simple_tag/simple_tag.py`` (``agent_reward``) on each
    coordinate ``x = |p_d| / half_width``: ``0`` below ``0.9``, ``10·(x − 0.9)`` up to
    ``1``, then ``min(exp(2x − 2), 10)``.

    Args:
        pos: positions ``[..., D]``.
        half_width: half-width of the arena (mpe2: 1).
    """
    x = np.abs(pos) / half_width
    inside = np.where(x < 0.9, 0.0, (x - 0.9) * 10.0)
    outside = np.minimum(np.exp(np.minimum(2.0 * x - 2.0, 10.0)), 10.0)
    return np.where(x < 1.0, inside, outside).sum(axis=-1)
