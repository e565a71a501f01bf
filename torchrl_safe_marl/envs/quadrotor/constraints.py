"""Pair-distance constraints of a quadrotor swarm and their jacobian in the velocity command.

PyFlyt's flight controller reaches a commanded velocity only after a lag (its velocity
loop, then attitude, then motors). Modelled as a first-order lag of time constant
``lag`` (``τ``), a drone at ``p`` flying ``v`` and commanded ``u`` from now on is, ``t``
seconds later, at

    p(t) = p + b(t)·v + (t − b(t))·u,   b(t) = τ·(1 − e^{−t/τ})   (b = 0 for τ = 0).

For drone ``i`` and each of its ``K`` nearest drones ``j`` (by the distance below,
nearest first), over the look-ahead ``t ∈ (0, horizon]`` (``steps`` points) with both
drones commanded to hover (``u = 0``, their *braking paths*):

    c_ij(s) = clearance − min_t ‖r_ij(t)‖,   r_ij(t) = p_i − p_j + b(t)·(v_i − v_j),

safe iff ``c ≤ 0``: for drones at rest, ``clearance`` minus their distance. At first
order in drone ``i``'s command ``u_i = max_speed · a_i`` (horizontal), at the closest
time ``t*`` (the latest of them on a tie: a pair at rest is equally close all along),

    c_ij(s′) ≈ c_ij(s) + g_ijᵀ a_i,   g_ij = −max_speed · (t* − b(t*)) · r_ij(t*)_xy / ‖r_ij(t*)‖,

the key the safety layer reads; the partner's jacobian is ``−g`` (``constraint_partner``
names it). With ``lag=0`` and ``horizon`` one agent step this is the literal first-order
model of the next step, ``g = −dt · max_speed · (p_i − p_j)_xy / ‖p_i − p_j‖``; a longer
look-ahead and the lag let the layer brake before the drones' momentum carries them
together.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

_EPS = 1e-9
TIE_TOLERANCE = 1e-6  # metres: distances this close count as the same closest distance


class PairConstraints(NamedTuple):
    """Constraint values ``[N, K]``, their jacobian ``[N, K, 2]`` and partners ``[N, K]``."""

    value: np.ndarray
    jacobian: np.ndarray
    partner: np.ndarray


def braking_drift(times: np.ndarray, lag: float) -> np.ndarray:
    """``b(t) = τ·(1 − e^{−t/τ})``: how far (in seconds of the current velocity) a drone
    commanded to hover still travels in ``t`` seconds."""
    if lag == 0:
        return np.zeros_like(times)
    return lag * -np.expm1(-times / lag)


def pair_constraints(
    position: np.ndarray,
    velocity: np.ndarray,
    n_constraints: int,
    clearance: float,
    max_speed: float,
    horizon: float,
    lag: float,
    step: float,
    steps: int = 8,
) -> PairConstraints:
    """Each drone's constraints against its ``n_constraints`` nearest drones (module docstring).

    Args:
        position: drone positions ``[N, 3]`` (world frame, m).
        velocity: drone velocities ``[N, 3]`` (m/s).
        n_constraints: ``K``.
        clearance: the smallest safe distance between two drones' centres (m).
        max_speed: the velocity command of a unit action (m/s).
        horizon: the look-ahead (s).
        lag: the velocity loop's time constant ``τ`` (s), 0 for an instant response.
        step: one agent step ``dt`` (s), the time the command acts before the next.
        steps: points of the look-ahead the distance is taken at.

    Returns:
        :class:`PairConstraints`, nearest partner first (ties in index order).

    Examples:
        >>> position = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
        >>> out = pair_constraints(position, np.zeros((2, 3)), 1, 0.25, 1.0, 0.5, 0.0, 0.1)
        >>> out.value[:, 0], out.jacobian[0, 0], out.partner[:, 0]
        (array([-0.75, -0.75]), array([ 0.1, -0. ]), array([1, 0]))
    """
    n_drones = len(position)
    times = horizon * np.arange(1, steps + 1) / steps  # [T]
    drift = braking_drift(times, lag)  # [T]
    offset = position[:, None, :] - position[None, :, :]  # p_i − p_j, [N, N, 3]
    closing = velocity[:, None, :] - velocity[None, :, :]  # v_i − v_j, [N, N, 3]
    path = offset[:, :, None, :] + drift[:, None] * closing[:, :, None, :]  # [N, N, T, 3]
    distance = np.sqrt((path**2).sum(-1))  # [N, N, T]
    nearest = distance.min(-1)  # [N, N]
    # t*: the latest time at the closest distance (for a pair at rest every time is, and a
    # command towards the partner closes the distance most at the end of the look-ahead)
    at_closest = distance <= nearest[..., None] + TIE_TOLERANCE
    closest = steps - 1 - at_closest[..., ::-1].argmax(-1)  # t* index, [N, N]
    nearest[np.arange(n_drones), np.arange(n_drones)] = np.inf  # no self-pairs
    partner = np.argsort(nearest, axis=1, kind="stable")[:, :n_constraints]  # [N, K]
    rows = np.arange(n_drones)[:, None]
    at = closest[rows, partner]  # [N, K]
    near = nearest[rows, partner]  # [N, K]
    direction = path[rows, partner, at, :2] / np.maximum(near, _EPS)[..., None]  # [N, K, 2]
    # one step of u_i moves p_i by (dt − b(dt))·u_i and v_i by e·u_i, e = 1 − e^{−dt/τ},
    # so the braking path's point at t* by (dt − b(dt) + b(t*)·e)·u_i
    response = 1.0 - np.exp(-step / lag) if lag > 0 else 1.0
    step_drift = braking_drift(np.array(step), lag)
    command_gain = max_speed * (step - step_drift + drift[at] * response)  # [N, K]
    return PairConstraints(clearance - near, -command_gain[..., None] * direction, partner)
