"""Speed-limit constraints: each axis of an agent's next velocity within ``±limit``.

One step of the world (:meth:`.World.step`) damps the velocity and adds the force,
``v' = (1 − damping)·v + (dt/m)·F`` (before the world's own speed clip), so for the
two signs ``s = ±1`` of every axis ``d`` the constraint on the next velocity is

    c(s') = s·v'_d − limit = [s·(1 − damping)·v_d − limit] + s·(dt/m)·F_d ,

linear in the force: the bracket is the value published for the state (the velocity
the agent coasts to with no force) and ``s·(dt/m)·∂F_d/∂a`` its jacobian, so that the
safety layer's ``c + gᵀa ≤ 0`` is exact apart from the contact forces. A scenario uses
it beside its collision constraints with :meth:`.Constraints.cat`.
"""

from __future__ import annotations

import numpy as np

from torchrl_safe_marl.envs.scenarios.base import Constraints
from torchrl_safe_marl.envs.world import World


def speed_limit_constraints(
    world: World, limit: float, force_jacobian: np.ndarray | float | None
) -> Constraints:
    """``2·D`` constraints an agent, ``±v'_d ≤ limit``, ordered ``+x, −x, +y, −y, …``.

    Args:
        world: the batched world; agents are entities ``0 .. N-1``.
        limit: the largest speed along an axis.
        force_jacobian: ``∂F/∂a`` ``[B, N, D, A]``; or, for a force ``F = g·a``, its gain
            ``g`` (a scalar or ``[N]``); or ``None`` (no analytic jacobian), as in
            :func:`.constraints.collision_constraints`.

    Returns:
        :class:`Constraints` with ``K = 2·D`` columns and partner ``-1`` (no other agent).

    Examples:
        >>> from torchrl_safe_marl.envs.world import EntitySpec
        >>> spec = EntitySpec.build(np.full(2, 0.05), np.ones(2, bool), np.ones(2, bool))
        >>> world = World(1, 2, spec, dt=0.1, damping=0.5)
        >>> world.vel[0, 0] = (0.4, -0.2)
        >>> terms = speed_limit_constraints(world, 0.3, force_jacobian=1.0)
        >>> terms.value[0, 0].round(3).tolist()  # coasting to (0.2, -0.1)
        [-0.1, -0.5, -0.4, -0.2]
        >>> terms.jacobian[0, 0].tolist()
        [[0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1]]
    """
    n_agents, dim_p = world.n_agents, world.dim_p
    signs = np.tile([1.0, -1.0], dim_p)  # [2·D]
    axes = np.repeat(np.arange(dim_p), 2)  # [2·D]
    coasting = (1.0 - world.damping) * world.agent_vel  # [B, N, D]
    value = signs * coasting[..., axes] - float(limit)  # [B, N, 2·D]
    # ∂c/∂F: s·dt/m on the constraint's own axis, [N, 2·D, D]
    dc_df = np.zeros((n_agents, 2 * dim_p, dim_p))
    dc_df[:, np.arange(2 * dim_p), axes] = signs
    dc_df *= (world.dt / world.entities.mass[:n_agents])[:, None, None]
    if force_jacobian is None:
        jacobian = None
    elif np.ndim(force_jacobian) <= 1:
        gain = np.broadcast_to(np.asarray(force_jacobian, float), (n_agents,))
        jacobian = np.repeat((dc_df * gain[:, None, None])[None], world.num_envs, axis=0)
    else:
        jacobian = np.einsum("nkd,bnda->bnka", dc_df, force_jacobian)
    partner = np.full(value.shape, -1, dtype=np.int64)
    return Constraints(value, jacobian, partner)
