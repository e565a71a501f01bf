"""Batched projections of actions onto linearized safety constraints.

Dalal et al. (2018, arXiv 1801.08757) correct an action ``ã`` by solving, for every
agent and every step,

    a* = argmin_a ½‖a − ã‖²   s.t.   c_k + g_kᵀa ≤ C_k   for k = 1..K        (eq. 4)

where ``c_k`` is the current value of constraint ``k`` and ``g_k = ∂c_k/∂a`` its
jacobian, so that ``c_k + g_kᵀa`` is the linearized value after the step (eq. 2).
Three projections, all batched over arbitrary leading dimensions:

* :func:`closed_form_projection`: Dalal's proposition 1, exact with at most one
  active constraint, ``λ* = [(g_kᵀã + c_k − C_k)/(g_kᵀg_k)]⁺``, ``a* = ã − λ* g_k``.
* :func:`qp_projection`: the exact solution with all ``K`` constraints and the action
  box ``low ≤ a ≤ high``, optionally with soft constraints (Sheebaelhamd et al. 2021,
  arXiv 2108.03952): a slack ``ε_k ≥ 0`` on each constraint, penalised by ``ρ Σ_k ε_k``,
  which keeps the problem feasible whatever the state.
* :func:`joint_projection`: the exact solution over the joint action of all agents of
  one environment, for constraints that couple two agents (pair distances).

The exact ones are solved by :func:`~torchrl_safe_marl.safety.qp.solve_box_qp`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from torchrl_safe_marl.safety.qp.driver import DEFAULT_MAX_ITER, DEFAULT_TOL, solve_box_qp
from torchrl_safe_marl.safety.qp.problem import (
    _bounds,
    _check_no_nan,
    _offsets,
    _times,
    _violation,
)

__all__ = [
    "DEFAULT_MAX_ITER",
    "DEFAULT_TOL",
    "ProjectionResult",
    "closed_form_projection",
    "joint_constraint_matrix",
    "joint_projection",
    "qp_projection",
]


class ProjectionResult(NamedTuple):
    """Output of a projection.

    Attributes:
        action: the projected action ``a*``, same shape as the input action.
        multipliers: the constraint multipliers ``λ ≥ 0``, same shape as the
            constraint values ``[*, K]`` (``[*, N, K]`` for the joint projection).
        violation: ``max_k [c_k + g_kᵀa* − C_k]⁺`` of each agent, ``[*]``
            (``[*, N]`` for the joint projection), the residual of the hard
            linearized constraints at the returned action.
        feasible: ``violation ≤ tol``, bool, same shape as ``violation``.
        residual: the solver's KKT residual, same shape as ``violation``
            (zero for the closed form, which is exact for its own problem).
        iterations: number of dual iterations run (0 for the closed form).
    """

    action: Tensor
    multipliers: Tensor
    violation: Tensor
    feasible: Tensor
    residual: Tensor
    iterations: int


def _check_per_agent_shapes(action: Tensor, constraint: Tensor, jacobian: Tensor) -> None:
    if action.dim() < 1 or constraint.dim() < 1:
        raise ValueError(
            f"action {tuple(action.shape)} and constraint {tuple(constraint.shape)} need "
            "at least one dimension: expected action [*, A], constraint [*, K], jacobian [*, K, A]"
        )
    lead, n_actions, n_constraints = action.shape[:-1], action.shape[-1], constraint.shape[-1]
    expected_jacobian = (*lead, n_constraints, n_actions)
    if constraint.shape[:-1] != lead or tuple(jacobian.shape) != expected_jacobian:
        raise ValueError(
            "shape mismatch: expected action [*, A], constraint [*, K], jacobian [*, K, A] with "
            f"the same leading dims, got action {tuple(action.shape)}, constraint "
            f"{tuple(constraint.shape)}, jacobian {tuple(jacobian.shape)} (expected jacobian "
            f"{expected_jacobian})"
        )


def _flatten_lead(tensor: Tensor, n_trailing: int) -> Tensor:
    """Merge all but the last ``n_trailing`` dims into one (also for empty tensors)."""
    split = tensor.dim() - n_trailing
    return tensor.reshape(math.prod(tensor.shape[:split]), *tensor.shape[split:])


# ----------------------------------------------------------------------- closed form


def closed_form_projection(
    action: Tensor,
    constraint: Tensor,
    jacobian: Tensor,
    threshold: float | Tensor = 0.0,
    *,
    eps: float = 1e-12,
    tol: float = DEFAULT_TOL,
) -> ProjectionResult:
    """Dalal et al.'s closed-form safety layer (proposition 1), batched.

    For each constraint ``λ_k = [(g_kᵀã + c_k − C_k)/(g_kᵀg_k)]⁺`` (eq. 5); the one
    with the largest multiplier is applied, ``a* = ã − λ_{k*} g_{k*}`` (eq. 6). This is
    the exact projection when at most one constraint is active; the action box is
    not considered. A constraint with ``g_k = 0`` gets ``λ_k = 0`` (no action can
    change it).

    Args:
        action: the action to correct ``ã``, ``[*, A]``.
        constraint: current constraint values ``c``, ``[*, K]``.
        jacobian: ``g = ∂c/∂a``, ``[*, K, A]``.
        threshold: ``C``, broadcastable to ``[*, K]`` (safe iff ``c ≤ C``).

    Keyword Args:
        eps: smallest ``g_kᵀg_k`` treated as non-zero.
        tol: tolerance of the returned ``feasible`` flag.

    Returns:
        :class:`ProjectionResult`; ``multipliers`` is zero except at ``k*``.

    Examples:
        >>> a = torch.tensor([[1.0, 0.0]])
        >>> c = torch.tensor([[0.0]])
        >>> g = torch.tensor([[[1.0, 0.0]]])
        >>> closed_form_projection(a, c, g).action
        tensor([[0., 0.]])
    """
    _check_no_nan("action", action)
    _check_no_nan("constraint", constraint, allow_inf=True)
    _check_no_nan("jacobian", jacobian)
    _check_per_agent_shapes(action, constraint, jacobian)
    offset = _offsets(constraint, threshold)  # [*, K], C - c
    linear = (jacobian * action.unsqueeze(-2)).sum(-1)  # [*, K], gᵀã
    norm_sq = (jacobian * jacobian).sum(-1)  # [*, K]
    excess = linear - offset  # gᵀã + c − C
    lam_all = torch.where(
        norm_sq > eps, torch.relu(excess) / norm_sq.clamp_min(eps), torch.zeros_like(excess)
    )
    if lam_all.shape[-1] == 0:
        lam_all = excess.new_zeros(excess.shape)
        safe_action = action.clone()
    else:
        best = lam_all.argmax(-1, keepdim=True)  # [*, 1]
        lam_best = lam_all.gather(-1, best)  # [*, 1]
        g_best = jacobian.gather(-2, best.unsqueeze(-1).expand(*best.shape, jacobian.shape[-1]))
        safe_action = action - lam_best * g_best.squeeze(-2)
        lam_all = torch.zeros_like(lam_all).scatter(-1, best, lam_best)
    violation = _violation(safe_action, jacobian, offset)
    return ProjectionResult(
        action=safe_action,
        multipliers=lam_all,
        violation=violation,
        feasible=violation <= tol,
        residual=torch.zeros_like(violation),
        iterations=0,
    )


# -------------------------------------------------------------------------- per agent


def qp_projection(
    action: Tensor,
    constraint: Tensor,
    jacobian: Tensor,
    threshold: float | Tensor = 0.0,
    *,
    low: float | Tensor | None = -1.0,
    high: float | Tensor | None = 1.0,
    soft: bool = False,
    rho: float = 100.0,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
) -> ProjectionResult:
    """Exact projection on all ``K`` linearized constraints and the action box.

    Solves, independently for every leading index,

        min_a ½‖a − ã‖² [+ ρ Σ_k ε_k]   s.t.   c_k + g_kᵀa ≤ C_k [+ ε_k],  ε ≥ 0,
        low ≤ a ≤ high

    (Dalal et al. eq. 4 with the box; the bracketed slack is the soft version of
    Sheebaelhamd et al. 2021, always feasible). See
    :func:`~torchrl_safe_marl.safety.qp.solve_box_qp`.

    Args:
        action: ``ã``, ``[*, A]``.
        constraint: ``c``, ``[*, K]``.
        jacobian: ``g``, ``[*, K, A]``.
        threshold: ``C``, broadcastable to ``[*, K]``.

    Keyword Args:
        low: lower action bound, broadcastable to ``[*, A]``; ``None`` for none.
        high: upper action bound, broadcastable to ``[*, A]``; ``None`` for none.
        soft: add the slack ``ε`` with penalty ``ρ‖ε‖₁``.
        rho: the slack penalty ``ρ`` (used when ``soft``); the soft solution equals
            the hard one whenever the hard multipliers are all below ``ρ``.
        tol: tolerance of the solver and of the ``feasible`` flag.
        max_iter: cap on the dual iterations.

    Returns:
        :class:`ProjectionResult` with multipliers ``[*, K]`` and per-agent
        ``violation``/``feasible``/``residual`` ``[*]``.

    Examples:
        >>> a = torch.tensor([[0.9, 0.9]])
        >>> c = torch.zeros(1, 2)
        >>> g = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
        >>> qp_projection(a, c, g, threshold=0.5).action
        tensor([[0.5000, 0.5000]])
    """
    _check_no_nan("action", action)
    _check_no_nan("constraint", constraint, allow_inf=True)
    _check_no_nan("jacobian", jacobian)
    _check_per_agent_shapes(action, constraint, jacobian)
    offset = _offsets(constraint, threshold)
    low_t, high_t = _bounds(low, high, action)
    lead = action.shape[:-1]
    x, lam, residual, iterations = solve_box_qp(
        _flatten_lead(action, 1),
        _flatten_lead(jacobian, 2),
        _flatten_lead(offset, 1),
        _flatten_lead(low_t, 1),
        _flatten_lead(high_t, 1),
        rho=rho if soft else None,
        tol=tol,
        max_iter=max_iter,
    )
    safe_action = x.reshape(action.shape)
    violation = _violation(safe_action, jacobian, offset)
    return ProjectionResult(
        action=safe_action,
        multipliers=lam.reshape(constraint.shape),
        violation=violation,
        feasible=violation <= tol,
        residual=residual.reshape(lead),
        iterations=iterations,
    )


# ------------------------------------------------------------------------------ joint


def joint_constraint_matrix(jacobian: Tensor, partner: Tensor, partner_jacobian: Tensor) -> Tensor:
    """Dense constraint matrix of the joint action of ``N`` agents.

    Row ``i·K + k`` holds constraint ``k`` of agent ``i``: ``jacobian[i, k]`` in agent
    ``i``'s block of columns and ``partner_jacobian[i, k]`` in the block of agent
    ``partner[i, k]`` (nothing where the partner is ``-1``). The matrix is sized
    from the number of agents and constraints, ``[*, N·K, N·A]``.

    Args:
        jacobian: ``∂c_ik/∂a_i``, ``[*, N, K, A]``.
        partner: partner index in ``[-1, N)``, ``[*, N, K]`` int64.
        partner_jacobian: ``∂c_ik/∂a_partner``, ``[*, N, K, A]``.

    Returns:
        the matrix ``[*, N·K, N·A]``.
    """
    *lead, n_agents, n_constraints, n_actions = jacobian.shape
    eye = torch.eye(n_agents, dtype=jacobian.dtype, device=jacobian.device)  # [N, N]
    own = eye[:, None, :, None] * jacobian.unsqueeze(-2)  # [*, N, K, N, A]
    has_partner = partner >= 0
    partner_onehot = torch.nn.functional.one_hot(
        partner.clamp_min(0), n_agents
    ) * has_partner.unsqueeze(-1)  # [*, N, K, N]
    coupled = partner_onehot.to(jacobian.dtype).unsqueeze(-1) * partner_jacobian.unsqueeze(-2)
    return (own + coupled).reshape(*lead, n_agents * n_constraints, n_agents * n_actions)


def joint_projection(
    action: Tensor,
    constraint: Tensor,
    jacobian: Tensor,
    partner: Tensor,
    partner_jacobian: Tensor | None = None,
    threshold: float | Tensor = 0.0,
    *,
    low: float | Tensor | None = -1.0,
    high: float | Tensor | None = 1.0,
    soft: bool = False,
    rho: float = 100.0,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
) -> ProjectionResult:
    """Exact projection of the joint action of all agents of each environment.

    Solves, for every leading index (one environment),

        min_{a_1..a_N} Σ_i ½‖a_i − ã_i‖² [+ ρ Σ ε]
        s.t. c_ik + g_ikᵀ a_i + g'_ikᵀ a_{j(i,k)} ≤ C_ik [+ ε_ik],  low ≤ a_i ≤ high

    where ``j(i, k) = partner[i, k]`` is the other agent a constraint couples to
    (``-1``: none, e.g. obstacles or walls) and ``g'`` its jacobian (``-g`` by
    default, as for a pair distance ``‖q_i − q_j‖``). The QP has ``N·A`` variables
    and ``N·K`` rows (:func:`joint_constraint_matrix`), so it works for any number
    of agents; the same pair seen by both agents gives two identical rows, which is
    harmless. Compared with per-agent projections, the agents share the correction
    of a pair constraint instead of each making all of it.

    Args:
        action: ``ã``, ``[*, N, A]``.
        constraint: ``c``, ``[*, N, K]``.
        jacobian: ``∂c_ik/∂a_i``, ``[*, N, K, A]``.
        partner: ``[*, N, K]`` integer, in ``[-1, N)``, not the agent itself.
        partner_jacobian: ``∂c_ik/∂a_j``, ``[*, N, K, A]``; ``None`` for ``-jacobian``.
        threshold: ``C``, broadcastable to ``[*, N, K]``.

    Keyword Args:
        low, high, soft, rho, tol, max_iter: as in :func:`qp_projection`.

    Returns:
        :class:`ProjectionResult` with multipliers ``[*, N, K]`` and ``violation``,
        ``feasible`` per agent ``[*, N]`` (the agent's own constraints, with the
        partners' projected actions), ``residual`` per environment broadcast to
        ``[*, N]``.

    Examples:
        >>> a = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]])  # two agents heading together
        >>> g = torch.tensor([[[[1.0, 0.0]], [[-1.0, 0.0]]]])
        >>> partner = torch.tensor([[[1], [0]]])
        >>> out = joint_projection(a, torch.zeros(1, 2, 1), g, partner, threshold=1.0)
        >>> out.action
        tensor([[[ 0.5000,  0.0000],
                 [-0.5000,  0.0000]]])
    """
    partner, partner_jacobian = _checked_joint_arguments(
        action, constraint, jacobian, partner, partner_jacobian
    )
    offset = _offsets(constraint, threshold)  # [*, N, K]
    low_t, high_t = _bounds(low, high, action)
    matrix = joint_constraint_matrix(jacobian, partner, partner_jacobian)  # [*, NK, NA]
    return _solve_joint(action, matrix, offset, low_t, high_t, rho if soft else None, tol, max_iter)


def _solve_joint(
    action: Tensor,
    matrix: Tensor,
    offset: Tensor,
    low: Tensor,
    high: Tensor,
    rho: float | None,
    tol: float,
    max_iter: int,
) -> ProjectionResult:
    """:func:`joint_projection`'s QP, one an environment, and its result: ``action``
    ``[*, N, A]``, the joint rows ``matrix`` ``[*, NK, NA]``, ``offset`` ``[*, N, K]`` and the
    bounds ``low``, ``high`` ``[*, N, A]``; ``rho`` the slack penalty (``None``: hard)."""
    *lead, n_agents, n_actions = action.shape
    n_constraints = offset.shape[-1]
    expected_c = (*lead, n_agents, n_constraints)
    n_envs = math.prod(lead)
    flat_matrix = matrix.reshape(
        n_envs, n_agents * n_constraints, n_agents * n_actions
    )  # [E, NK, NA]
    x, lam, residual, iterations = solve_box_qp(
        action.reshape(n_envs, n_agents * n_actions),
        flat_matrix,
        offset.reshape(n_envs, n_agents * n_constraints),
        low.reshape(n_envs, n_agents * n_actions),
        high.reshape(n_envs, n_agents * n_actions),
        rho=rho,
        tol=tol,
        max_iter=max_iter,
    )
    safe_action = x.reshape(action.shape)
    excess = _times(flat_matrix, x).reshape(expected_c) - offset
    violation = (
        torch.relu(excess).amax(-1) if n_constraints else excess.new_zeros(excess.shape[:-1])
    )
    return ProjectionResult(
        action=safe_action,
        multipliers=lam.reshape(expected_c),
        violation=violation,
        feasible=violation <= tol,
        residual=residual.reshape(*lead, 1).expand(*lead, n_agents),
        iterations=iterations,
    )


def _checked_joint_arguments(
    action: Tensor,
    constraint: Tensor,
    jacobian: Tensor,
    partner: Tensor,
    partner_jacobian: Tensor | None,
) -> tuple[Tensor, Tensor]:
    """The arguments of :func:`joint_projection` checked (a ``ValueError`` naming what is
    wrong): ``partner`` as ``long`` and the partner jacobian (``-jacobian`` for ``None``)."""
    _check_no_nan("action", action)
    _check_no_nan("constraint", constraint, allow_inf=True)
    _check_no_nan("jacobian", jacobian)
    if action.dim() < 2:
        raise ValueError(
            f"action has shape {tuple(action.shape)}, expected [*, N, A] for the joint projection"
        )
    *lead, n_agents, n_actions = action.shape
    n_constraints = constraint.shape[-1] if constraint.dim() else 0
    expected_c = (*lead, n_agents, n_constraints)
    expected_g = (*expected_c, n_actions)
    if tuple(constraint.shape) != expected_c or tuple(jacobian.shape) != expected_g:
        raise ValueError(
            "shape mismatch: expected action [*, N, A], constraint [*, N, K], jacobian "
            f"[*, N, K, A], got action {tuple(action.shape)}, constraint "
            f"{tuple(constraint.shape)}, jacobian {tuple(jacobian.shape)} (expected jacobian "
            f"{expected_g})"
        )
    if (
        not torch.is_tensor(partner)
        or partner.dtype.is_floating_point
        or partner.dtype == torch.bool
    ):
        raise ValueError("partner must be an integer tensor [*, N, K]")
    if tuple(partner.shape) != expected_c:
        raise ValueError(
            f"partner has shape {tuple(partner.shape)}, expected [*, N, K] = {expected_c}"
        )
    partner = partner.to(torch.long)
    if ((partner < -1) | (partner >= n_agents)).any():
        raise ValueError(f"partner indices must lie in [-1, {n_agents}), got {partner.unique()}")
    own_index = torch.arange(n_agents, device=partner.device).view(n_agents, 1)
    if (partner == own_index).any():
        raise ValueError("partner[..., i, k] == i: a constraint cannot couple an agent to itself")
    if partner_jacobian is None:
        return partner, -jacobian
    _check_no_nan("partner_jacobian", partner_jacobian)
    if tuple(partner_jacobian.shape) != expected_g:
        raise ValueError(
            f"partner_jacobian has shape {tuple(partner_jacobian.shape)}, expected "
            f"[*, N, K, A] = {expected_g}"
        )
    return partner, partner_jacobian
