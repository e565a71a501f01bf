"""Start positions and targets of a quadrotor swarm, in the horizontal plane.

* ``"swap"``: the antipodal swap, the standard crossing test (GCBF+'s Crazyflie
  swap): the drones evenly spaced on a circle, each flying to the point opposite its
  start, so that every straight path runs through the centre. The circle is turned
  by a random angle each episode and the starts jittered by a few centimetres, so
  that episodes differ.
* ``"random"``: starts and targets drawn uniformly in a square, each set at least
  ``min_separation`` apart (rejection sampling).
"""

from __future__ import annotations

import numpy as np

TARGET_MODES = ("swap", "random")
START_JITTER = 0.05  # metres, the swap's random offset of each start
MAX_DRAWS = 1000  # rejection-sampling attempts of one random placement


def swap_placement(
    n_drones: int, radius: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Starts on a circle of ``radius`` and their antipodes, ``([N, 2], [N, 2])``."""
    angle = rng.uniform(0.0, 2 * np.pi) + np.linspace(0.0, 2 * np.pi, n_drones, endpoint=False)
    ring = radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)  # [N, 2]
    start = ring + rng.uniform(-START_JITTER, START_JITTER, size=ring.shape)
    return start, -ring


def random_points(
    n_drones: int, half_width: float, min_separation: float, rng: np.random.Generator
) -> np.ndarray:
    """``n_drones`` points in ``[−half_width, half_width]²``, pairwise ``min_separation`` apart.

    Raises:
        ValueError: when no such placement is found (the square too small for them).
    """
    points = np.zeros((0, 2))
    for _ in range(MAX_DRAWS * n_drones):
        candidate = rng.uniform(-half_width, half_width, size=2)
        if len(points) == 0 or np.min(np.linalg.norm(points - candidate, axis=1)) >= min_separation:
            points = np.vstack([points, candidate])
            if len(points) == n_drones:
                return points
    raise ValueError(
        f"cannot place {n_drones} drones {min_separation} m apart in a square of half-width "
        f"{half_width} m: enlarge the arena or lower n_agents"
    )


def placement(
    mode: str, n_drones: int, radius: float, min_separation: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Starts and targets ``([N, 2], [N, 2])`` of ``mode`` (:data:`TARGET_MODES`).

    Args:
        mode: ``"swap"`` (a circle of ``radius``) or ``"random"`` (a square of
            half-width ``radius``).
        n_drones: ``N``.
        radius: the circle's radius or the square's half-width (metres).
        min_separation: the smallest distance between two random starts or targets.
        rng: the episode's generator.
    """
    if mode == "swap":
        return swap_placement(n_drones, radius, rng)
    start = random_points(n_drones, radius, min_separation, rng)
    return start, random_points(n_drones, radius, min_separation, rng)
