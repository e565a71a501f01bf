"""Batched projections of actions onto linearized safety constraints.

Dalal et al. (2018, arXiv 1801.08757) correct an action ``ã`` by solving, for every
agent and every step,

    a* = argmin_a ½‖a − ã‖²   s.t.   c_k + g_kᵀa ≤ C_k   for k = 1..K        (eq. 4)

where ``c_k`` is the current value of constraint ``k`` and ``g_k`` its sensitivity to
the action, so that ``c_k + g_kᵀa`` is the linearized value after the step (eq. 2).
This module solves that problem in three ways, all batched over arbitrary leading
dimensions and free of per-sample Python loops or external solvers:

* :func:`closed_form_projection`: Dalal's proposition 1, exact with at most one
  active constraint, ``λ* = [(g_kᵀã + c_k − C_k)/(g_kᵀg_k)]⁺``, ``a* = ã − λ* g_k``.
* :func:`qp_projection`: the exact solution with all ``K`` constraints and the action
  box ``low ≤ a ≤ high``, optionally with soft constraints (Sheebaelhamd et al. 2021,
  arXiv 2108.03952): a slack ``ε_k ≥ 0`` on each constraint, penalised by ``ρ Σ_k ε_k``,
  which keeps the problem feasible whatever the state.
* :func:`joint_projection`: the exact solution over the joint action of all agents of
  one environment, for constraints that couple two agents (pair distances).

The exact solvers reduce to the box-constrained QP of :func:`solve_box_qp`,
``min ½‖x − x̃‖² [+ ρ Σ ε] s.t. Gx ≤ h [+ ε], ε ≥ 0, low ≤ x ≤ high``. Its dual, with
the box kept in the primal, is

    d(λ) = min_{low ≤ x ≤ high} ½‖x − x̃‖² + λᵀ(Gx − h),   x(λ) = clip(x̃ − Gᵀλ, low, high),

maximised over ``λ ≥ 0`` (hard) or ``0 ≤ λ ≤ ρ`` (soft: the ℓ1 slack penalty becomes
a bound on the multipliers). A sample is solved when the natural residual
``‖λ − Π_[0,ρ](λ + ∇d(λ))‖_∞``, ``∇d(λ) = G x(λ) − h``, is below ``tol``; it bounds
at once the constraint violation, the complementary slackness and the multipliers'
sign, while stationarity ``x − x̃ + Gᵀλ + μ = 0`` (``μ`` the box multipliers) holds
exactly by construction of ``x(λ)``. The solver tries, in order: ``λ = 0`` (no
constraint active: ``x = clip(x̃)``); for large working sets, Dalal's
single-constraint multipliers; for small ones (the few agents of one env step whose
constraints are active, with a small action dimension), every active set of the
rows and the box, solved exactly and all at once, first without and then with
multipliers at ``ρ``; and for what is left a batched interior-point method whose
identified active set is solved exactly. Solved samples leave the working set, so
the cost is driven by the agents whose constraints are active, and a call on one
env step runs a fixed, small number of tensor operations.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
from collections.abc import Iterator
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "ProjectionResult",
    "closed_form_projection",
    "joint_constraint_matrix",
    "joint_projection",
    "qp_projection",
    "solve_box_qp",
]

DEFAULT_TOL = 1e-5
DEFAULT_MAX_ITER = 100
_DIVERGED = 1e10
_TINY = 1e-200
_POLISH_BELOW = 1e-3
_ENUMERATION_BUDGET = 1 << 13  # candidate active sets tried at once, over all problems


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


# ----------------------------------------------------------------------------- checks


def _check_no_nan(name: str, tensor: Tensor, allow_inf: bool = False) -> None:
    if not torch.is_tensor(tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if allow_inf:
        if torch.isnan(tensor).any():
            raise ValueError(f"{name} contains NaN")
    elif not torch.isfinite(tensor).all():
        kind = "NaN" if torch.isnan(tensor).any() else "inf"
        raise ValueError(f"{name} contains {kind}")


def _as_tensor(value: float | Tensor, like: Tensor) -> Tensor:
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _broadcast_or_raise(name: str, tensor: Tensor, shape: torch.Size, expected: str) -> Tensor:
    try:
        return tensor.expand(shape) if tensor.shape != shape else tensor
    except RuntimeError:
        raise ValueError(
            f"{name} has shape {tuple(tensor.shape)}, expected a shape broadcastable to "
            f"{expected} = {tuple(shape)}"
        ) from None


def _check_per_agent_shapes(action: Tensor, constraint: Tensor, grad: Tensor) -> None:
    if action.dim() < 1 or constraint.dim() < 1:
        raise ValueError(
            f"action {tuple(action.shape)} and constraint {tuple(constraint.shape)} need "
            "at least one dimension: expected action [*, A], constraint [*, K], grad [*, K, A]"
        )
    lead, n_actions, n_constraints = action.shape[:-1], action.shape[-1], constraint.shape[-1]
    expected_grad = (*lead, n_constraints, n_actions)
    if constraint.shape[:-1] != lead or tuple(grad.shape) != expected_grad:
        raise ValueError(
            "shape mismatch: expected action [*, A], constraint [*, K], grad [*, K, A] with "
            f"the same leading dims, got action {tuple(action.shape)}, constraint "
            f"{tuple(constraint.shape)}, grad {tuple(grad.shape)} (expected grad "
            f"{expected_grad})"
        )


def _bounds(low: float | Tensor | None, high: float | Tensor | None, action: Tensor):
    low_t = _as_tensor(-math.inf if low is None else low, action)
    high_t = _as_tensor(math.inf if high is None else high, action)
    _check_no_nan("low", low_t, allow_inf=True)
    _check_no_nan("high", high_t, allow_inf=True)
    low_t = _broadcast_or_raise("low", low_t, action.shape, "action [*, A]")
    high_t = _broadcast_or_raise("high", high_t, action.shape, "action [*, A]")
    if (low_t >= high_t).any():
        raise ValueError("the action box needs low < high in every coordinate")
    return low_t, high_t


def _offsets(constraint: Tensor, threshold: float | Tensor) -> Tensor:
    """``h = C − c`` (the right-hand side of ``gᵀa ≤ C − c``), checked."""
    threshold_t = _as_tensor(threshold, constraint)
    _check_no_nan("threshold", threshold_t, allow_inf=True)
    threshold_t = _broadcast_or_raise(
        "threshold", threshold_t, constraint.shape, "constraint [*, K]"
    )
    offset = threshold_t - constraint
    if torch.isnan(offset).any():
        raise ValueError("threshold - constraint is NaN (inf - inf) somewhere")
    if (offset == -math.inf).any():
        raise ValueError("constraint is +inf (or threshold -inf): no action can satisfy it")
    return offset


# ----------------------------------------------------------------------- closed form


def closed_form_projection(
    action: Tensor,
    constraint: Tensor,
    grad: Tensor,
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
        grad: sensitivities ``g``, ``[*, K, A]``.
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
    _check_no_nan("grad", grad)
    _check_per_agent_shapes(action, constraint, grad)
    offset = _offsets(constraint, threshold)  # [*, K], C - c
    linear = (grad * action.unsqueeze(-2)).sum(-1)  # [*, K], gᵀã
    norm_sq = (grad * grad).sum(-1)  # [*, K]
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
        g_best = grad.gather(-2, best.unsqueeze(-1).expand(*best.shape, grad.shape[-1]))
        safe_action = action - lam_best * g_best.squeeze(-2)
        lam_all = torch.zeros_like(lam_all).scatter(-1, best, lam_best)
    violation = _violation(safe_action, grad, offset)
    return ProjectionResult(
        action=safe_action,
        multipliers=lam_all,
        violation=violation,
        feasible=violation <= tol,
        residual=torch.zeros_like(violation),
        iterations=0,
    )


def _violation(action: Tensor, grad: Tensor, offset: Tensor) -> Tensor:
    """``max_k [g_kᵀa − h_k]⁺`` per problem (0 when ``K = 0``)."""
    excess = (grad * action.unsqueeze(-2)).sum(-1) - offset  # [*, K]
    if excess.shape[-1] == 0:
        return excess.new_zeros(excess.shape[:-1])
    return torch.relu(excess).amax(-1)


# ------------------------------------------------------------------------- the QP core


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    """Run the solver on one intra-op thread.

    Its tensors are small (batches of tiny factorisations), so threads gain little,
    and when a core is busy elsewhere (collector workers, other processes) every
    parallel region waits for it: milliseconds per operation.
    """
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _times(matrix: Tensor, vector: Tensor) -> Tensor:
    """``G v`` for ``G`` ``[P, M, D]`` and ``v`` ``[P, D]``, ``[P, M]``."""
    return torch.bmm(matrix, vector.unsqueeze(-1)).squeeze(-1)


def _transpose_times(matrix: Tensor, vector: Tensor) -> Tensor:
    """``Gᵀ v`` for ``G`` ``[P, M, D]`` and ``v`` ``[P, M]``, ``[P, D]``."""
    return torch.bmm(vector.unsqueeze(1), matrix).squeeze(1)


class _Problem(NamedTuple):
    """One batch of box QPs ``min ½‖x − x̃‖² s.t. Gx ≤ h, low ≤ x ≤ high``."""

    reference: Tensor  # [P, D]
    matrix: Tensor  # [P, M, D]
    offset: Tensor  # [P, M]
    low: Tensor  # [P, D]
    high: Tensor  # [P, D]

    def select(self, index: Tensor) -> _Problem:
        return _Problem(*(t[index] for t in self))

    def unclipped(self, lam: Tensor) -> Tensor:
        """``x̃ − Gᵀλ``, ``[P, D]``."""
        return self.reference - _transpose_times(self.matrix, lam)

    def primal(self, lam: Tensor) -> Tensor:
        """``x(λ) = clip(x̃ − Gᵀλ, low, high)``, the minimiser of the Lagrangian."""
        return torch.maximum(torch.minimum(self.unclipped(lam), self.high), self.low)

    def dual_grad(self, x: Tensor) -> Tensor:
        """``∇d(λ) = G x(λ) − h``, ``[P, M]``."""
        return _times(self.matrix, x) - self.offset

    def residual(self, lam: Tensor, upper: float) -> Tensor:
        """Natural residual ``‖λ − Π_[0,ρ](λ + ∇d(λ))‖_∞``, ``[P]``.

        Zero exactly at the solution: it bounds the violation of the rows with
        ``λ_k = 0``, the gap ``|g_kᵀx − h_k|`` of the rows with ``0 < λ_k < ρ`` and,
        with slack, the rows at ``λ_k = ρ`` from being satisfied with room to spare.
        """
        if lam.shape[-1] == 0:
            return lam.new_zeros(lam.shape[0])
        moved = (lam + self.dual_grad(self.primal(lam))).clamp(0.0, upper)
        return (lam - moved).abs().amax(-1)

    def polish(self, lam: Tensor, upper: float, box_side: Tensor | None = None) -> Tensor:
        """Solve the KKT system of an active set exactly.

        Constraints with ``0 < λ < ρ`` are taken as equalities, those at ``λ = ρ`` keep
        ``λ = ρ`` (their slack is positive), the others are dropped. Coordinates with
        ``box_side`` ``+1``/``-1`` are fixed at their upper/lower bound, the others are
        free (by default the side is read off ``x̃ − Gᵀλ``). With ``x̂`` the point so
        obtained for ``λ_S = 0``, the equalities ``G_S x = h_S`` read
        ``(G_S D G_Sᵀ) λ_S = G_S x̂ − h_S``, ``D`` the indicator of the free
        coordinates; a small ridge makes duplicated constraints harmless.

        Returns the multipliers, clipped to ``[0, ρ]``, ``[P, M]``.
        """
        at_upper = lam >= upper  # [P, M]
        equality = (lam > 0) & ~at_upper
        fixed = torch.where(at_upper, torch.full_like(lam, upper), torch.zeros_like(lam))
        if box_side is None:
            current = self.unclipped(lam)  # [P, D]
            box_side = (current >= self.high).to(torch.int8) - (current <= self.low).to(torch.int8)
        free = box_side == 0  # [P, D]
        bound = torch.where(box_side > 0, self.high, self.low)
        point = torch.where(free, self.unclipped(fixed), bound)  # [P, D], x̂
        gram = (self.matrix * free.unsqueeze(-2)) @ self.matrix.transpose(-1, -2)  # [P, M, M]
        pair = equality.unsqueeze(-1) & equality.unsqueeze(-2)
        scale = gram.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True).clamp_min(1.0)
        ridge = 1e-12 * scale  # [P, 1]
        diagonal = torch.where(equality, ridge, torch.ones_like(lam))  # [P, M]
        system = torch.where(pair, gram, torch.zeros_like(gram)) + torch.diag_embed(diagonal)
        rhs = torch.where(equality, self.dual_grad(point), torch.zeros_like(lam))
        factor, _ = torch.linalg.cholesky_ex(system)
        solution = torch.cholesky_solve(rhs.unsqueeze(-1), factor).squeeze(-1)
        return torch.where(equality, solution, fixed).clamp(0.0, upper)


class _InteriorPoint:
    """Mehrotra predictor–corrector interior-point method for a batch of box QPs.

    The box is appended to the constraint rows, ``G' = [G; I; −I]``,
    ``h' = [h; high; −low]`` (rows with an infinite right-hand side are masked out),
    and ``min ½‖x − x̃‖² [+ ρ Σ ε] s.t. G'x + s = h' [+ ε], s ≥ 0 [, ε ≥ 0]`` (the
    slack ``ε`` on the constraint rows only) is solved by Mehrotra's
    predictor–corrector method (Nocedal & Wright, *Numerical Optimization*, 2nd ed.,
    algorithm 16.4), with multipliers ``y`` on the rows and ``z`` on ``ε ≥ 0``
    (``y + z = ρ`` at the solution). Eliminating all but ``Δx`` leaves, per step, the
    ``D × D`` positive definite system

        (I + G'ᵀ W⁻¹ G') Δx = r,   W = diag(s/y [+ ε/z]),

    whose box rows only add to the diagonal; it is factorised once (batched Cholesky)
    for both the predictor and the corrector. A corrector that would not reduce the
    complementarity ``μ`` is replaced by a centring step (``σ = 0.3``, no
    second-order term), which stops the method from cycling between the vertices of
    thin feasible regions.
    """

    _FIELDS = (
        "matrix",
        "offset",
        "reference",
        "live",
        "slack_rows",
        "n_pairs",
        "x",
        "s",
        "y",
        "eps",
        "z",
    )

    def __init__(self, problem: _Problem, upper: float) -> None:
        self.soft = math.isfinite(upper)
        self.upper = upper
        self.n_rows = problem.offset.shape[-1]
        offset = torch.cat([problem.offset, problem.high, -problem.low], dim=1)  # [P, R]
        self.live = torch.isfinite(offset).to(offset.dtype)  # R = M + 2D rows
        self.matrix = problem.matrix * self.live[:, : self.n_rows].unsqueeze(-1)
        self.offset = torch.where(self.live > 0, offset, torch.ones_like(offset))
        self.reference = problem.reference
        self.slack_rows = torch.zeros_like(offset)
        if self.soft:
            self.slack_rows[:, : self.n_rows] = self.live[:, : self.n_rows]
        self.n_pairs = (self.live + self.slack_rows).sum(-1).clamp_min(1.0)  # [P]
        # a well-centred start, every complementary product equal to one, with the
        # soft multipliers at √ρ (far fewer iterations than 1 when ρ is large)
        ones = torch.ones_like(offset)
        y0 = ones.clone()
        if self.soft:
            y0[:, : self.n_rows] = min(math.sqrt(upper), 0.5 * upper)
        z0 = (upper - y0) if self.soft else ones
        self.x = torch.maximum(torch.minimum(problem.reference, problem.high), problem.low)
        self.s, self.y = 1.0 / y0, y0
        self.eps, self.z = 1.0 / z0, z0

    def select(self, keep: Tensor) -> None:
        for name in self._FIELDS:
            setattr(self, name, getattr(self, name)[keep])

    def state(self) -> tuple[Tensor, ...]:
        return self.x, self.s, self.y, self.eps, self.z

    def set_state(self, state: tuple[Tensor, ...]) -> None:
        self.x, self.s, self.y, self.eps, self.z = state

    def _rows(self, x: Tensor) -> Tensor:
        """``G'x`` (zero on masked rows), ``[P, R]``."""
        return torch.cat([_times(self.matrix, x), x, -x], dim=-1) * self.live

    def _rows_transpose(self, v: Tensor) -> Tensor:
        """``G'ᵀv``, ``[P, D]``."""
        v = v * self.live
        n_dims = self.x.shape[-1]
        box = v[:, self.n_rows : self.n_rows + n_dims] - v[:, self.n_rows + n_dims :]
        return _transpose_times(self.matrix, v[:, : self.n_rows]) + box

    def residuals(self) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
        """Dual, primal and slack residuals and the complementarity ``μ``."""
        r_dual = -(self.x - self.reference + self._rows_transpose(self.y))
        r_primal = -(self._rows(self.x) - self.slack_rows * self.eps + self.s - self.offset)
        r_slack = self.slack_rows * (self.upper - self.y - self.z) if self.soft else None
        products = self.live * self.s * self.y + self.slack_rows * self.eps * self.z
        return r_dual, r_primal, r_slack, products.sum(-1) / self.n_pairs

    def _direction(self, residuals, factor, weight, r_sy, r_ez):
        r_dual, r_primal, r_slack, _ = residuals
        r_hat = r_primal - r_sy / self.y
        if self.soft:
            r_hat = r_hat + self.slack_rows * (r_ez - self.eps * r_slack) / self.z
        rhs = r_dual + self._rows_transpose(r_hat / weight)  # [P, D]
        dx = torch.cholesky_solve(rhs.unsqueeze(-1), factor).squeeze(-1)
        dy = (self._rows(dx) - r_hat) / weight
        ds = (r_sy - self.s * dy) / self.y
        if self.soft:
            dz = self.slack_rows * (r_slack - dy)
            deps = self.slack_rows * (r_ez - self.eps * dz) / self.z
        else:
            dz = deps = torch.zeros_like(dy)
        return dx, ds, dy, deps, dz

    def _max_step(self, step) -> Tensor:
        """Largest ``α ≤ 1`` keeping ``s, y, ε, z`` non-negative, ``[P]``."""
        _, ds, dy, deps, dz = step
        values = torch.cat([self.s, self.y, self.eps, self.z], -1)
        deltas = torch.cat([ds, dy, deps, dz], -1)
        ratio = torch.where(deltas < 0, values / (-deltas).clamp_min(_TINY), math.inf)
        return ratio.amin(-1).clamp(max=1.0)

    def _mu_after(self, step, alpha) -> Tensor:
        _, ds, dy, deps, dz = step
        a = alpha.unsqueeze(-1)
        products = self.live * (self.s + a * ds) * (self.y + a * dy)
        if self.soft:
            products = products + self.slack_rows * (self.eps + a * deps) * (self.z + a * dz)
        return products.sum(-1) / self.n_pairs

    def iterate(self, residuals) -> None:
        """One predictor–corrector step."""
        mu = residuals[3]
        weight = self.s / self.y  # [P, R]
        if self.soft:
            weight = weight + self.slack_rows * self.eps / self.z
        inverse = self.live / weight
        n_dims = self.x.shape[-1]
        system = self.matrix.transpose(-1, -2) @ (
            self.matrix * inverse[:, : self.n_rows].unsqueeze(-1)
        )  # [P, D, D]
        box = inverse[:, self.n_rows : self.n_rows + n_dims] + inverse[:, self.n_rows + n_dims :]
        system.diagonal(dim1=-2, dim2=-1).add_(1.0 + box)
        factor, _ = torch.linalg.cholesky_ex(system)
        sy, ez = self.s * self.y, self.eps * self.z
        affine = self._direction(residuals, factor, weight, -sy, -ez)
        mu_affine = self._mu_after(affine, self._max_step(affine))
        sigma = (mu_affine / mu.clamp_min(_TINY)).clamp(0.0, 1.0).pow(3)
        target = (sigma * mu).unsqueeze(-1)
        _, ds, dy, deps, dz = affine
        step = self._direction(
            residuals, factor, weight, target - sy - ds * dy, target - ez - deps * dz
        )
        alpha = 0.99 * self._max_step(step)
        # safeguard: where the corrector would not reduce μ, take a centring step
        stalled = self._mu_after(step, alpha) > (1.0 - 0.1 * alpha) * mu
        if stalled.any():
            centre = (0.3 * mu).unsqueeze(-1)
            safe = self._direction(residuals, factor, weight, centre - sy, centre - ez)
            step = tuple(torch.where(stalled.unsqueeze(-1), b, a) for a, b in zip(step, safe))
            alpha = torch.where(stalled, 0.99 * self._max_step(step), alpha)
        a = alpha.unsqueeze(-1)
        dx, ds, dy, deps, dz = step
        self.x = self.x + a * dx
        self.s = (self.s + a * ds).clamp_min(_TINY)
        self.y = (self.y + a * dy).clamp_min(_TINY)
        if self.soft:
            self.eps = (self.eps + a * deps).clamp_min(_TINY)
            self.z = (self.z + a * dz).clamp_min(_TINY)

    def active_set(self, rows: Tensor) -> tuple[Tensor, Tensor]:
        """Active set read off the iterate (rows of ``rows``), for :meth:`_Problem.polish`.

        A row is active where its multiplier exceeds its slack, and (soft) at ``λ = ρ``
        where ``z < ε``; a coordinate is at a bound where that bound's multiplier
        exceeds the distance to it (Nocedal & Wright §16.6's identification).

        Returns:
            the rounded multipliers ``[p, M]`` and the box side (``+1`` at the upper
            bound, ``-1`` at the lower, ``0`` free) ``[p, D]``.
        """
        n_rows, n_dims = self.n_rows, self.x.shape[-1]
        s, y, live = self.s[rows], self.y[rows], self.live[rows]
        active = (y > s) & (live > 0)  # [p, R]
        lam = torch.where(active[:, :n_rows], y[:, :n_rows], torch.zeros_like(y[:, :n_rows]))
        if self.soft:
            at_upper = self.z[rows, :n_rows] < self.eps[rows, :n_rows]
            lam = torch.where(at_upper, torch.full_like(lam, self.upper), lam)
        at_high = active[:, n_rows : n_rows + n_dims]
        at_low = active[:, n_rows + n_dims :] & ~at_high
        return lam.clamp(0.0, self.upper), at_high.to(torch.int8) - at_low.to(torch.int8)


def solve_box_qp(
    reference: Tensor,
    matrix: Tensor,
    offset: Tensor,
    low: Tensor,
    high: Tensor,
    *,
    rho: float | None = None,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
) -> tuple[Tensor, Tensor, Tensor, int]:
    """Solve ``min ½‖x − x̃‖² [+ ρ Σ ε] s.t. Gx ≤ h [+ ε], ε ≥ 0, low ≤ x ≤ high``, batched.

    Samples already solved by ``x = clip(x̃)`` (no constraint active) are returned as
    they are. When the others are few enough (``_ENUMERATION_BUDGET`` candidates in
    all), every active set is tried at once (:func:`_enumerate_active_sets`), else
    Dalal's single-constraint multipliers first (:func:`_single_constraint`); each
    stage keeps the samples it solves. What remains goes through a batched
    interior-point method (:class:`_InteriorPoint`, computed in float64) until its
    residuals fall below ``tol²``; converged samples leave the working set. Its
    multipliers are then refined by solving the KKT system of the identified active
    set exactly (:meth:`_Problem.polish`), kept where that lowers the natural residual
    of the dual ``max_{0 ≤ λ ≤ ρ} d(λ)``,
    ``d(λ) = min_{low ≤ x ≤ high} ½‖x − x̃‖² + λᵀ(Gx − h)``. The returned point is ``x(λ) = clip(x̃ − Gᵀλ)``, so stationarity with the box
    multipliers ``μ = x̃ − Gᵀλ − x`` holds exactly, and the residual returned is that
    natural residual (constraint units).

    The solve runs without autograd; gradients of the returned ``x`` flow to ``x̃``
    and ``G`` through ``clip(x̃ − Gᵀλ*)`` with ``λ*`` held constant.

    Args:
        reference: ``x̃``, ``[P, D]``.
        matrix: ``G``, ``[P, M, D]``.
        offset: ``h``, ``[P, M]`` (``+inf`` for a row that never binds).
        low: lower bounds ``[P, D]`` (``-inf`` for none), ``low < high``.
        high: upper bounds ``[P, D]`` (``+inf`` for none).

    Keyword Args:
        rho: slack penalty ``ρ`` (soft constraints), ``None`` for hard constraints.
        tol: tolerance on the natural residual.
        max_iter: cap on the interior-point iterations (an infeasible hard problem
            runs to the cap and is reported through its residual: use ``rho``).

    Returns:
        ``(x, λ, residual, iterations)`` with shapes ``[P, D]``, ``[P, M]``, ``[P]``.

    Examples:
        >>> x, lam, res, _ = solve_box_qp(
        ...     torch.tensor([[1.0, 1.0]]), torch.tensor([[[1.0, 1.0]]]),
        ...     torch.tensor([[1.0]]), -torch.ones(1, 2), torch.ones(1, 2))
        >>> x
        tensor([[0.5000, 0.5000]])
    """
    if rho is not None and not rho > 0:
        raise ValueError(f"rho must be positive, got {rho}")
    if max_iter < 0:
        raise ValueError(f"max_iter must be non-negative, got {max_iter}")
    upper = math.inf if rho is None else float(rho)
    num_problems, n_rows = matrix.shape[0], matrix.shape[1]
    iterations = 0
    with torch.no_grad(), _one_thread():
        problem = _Problem(
            *(t.detach().to(torch.float64) for t in (reference, matrix, offset, low, high))
        )
        lam_out = problem.offset.new_zeros(num_problems, n_rows)
        residual_out = problem.residual(lam_out, upper)
        active = torch.nonzero(residual_out > 0).squeeze(-1)  # any constraint violated
        n_candidates = _num_active_sets(n_rows, reference.shape[-1], False)
        if active.numel() * n_candidates > _ENUMERATION_BUDGET:
            # one active constraint: Dalal's closed form is then the solution
            lam, residual = _single_constraint(problem.select(active), upper)
            lam_out[active], residual_out[active] = lam, residual
            active = active[residual > tol]
        for saturated in (False, True) if math.isfinite(upper) else (False,):
            if active.numel() == 0:
                break
            solved = _solve_by_enumeration(problem.select(active), upper, saturated)
            if solved is None:
                continue
            lam, residual = solved
            lam_out[active], residual_out[active] = lam, residual
            active = active[residual > tol]  # the working set
        if active.numel() > 0:
            current = problem.select(active)  # the QPs still being solved
            solver = _InteriorPoint(current, upper)
            lam_active = torch.zeros_like(current.offset)
            residual_active = torch.full_like(current.offset[:, 0], math.inf)
            index = torch.arange(active.numel(), device=active.device)  # into `active`
            while True:
                residuals = solver.residuals()
                diverged = (solver.y[:, :n_rows] > _DIVERGED).any(-1)
                last = iterations >= max_iter
                # polish where the active set may be readable, and everywhere at the end
                trial = (residuals[3] <= _POLISH_BELOW) | diverged | last
                finished = diverged | last
                if trial.any():
                    lam, residual = _best_multipliers(current, solver, trial, upper, final=last)
                    at = index[trial]
                    lam_active[at], residual_active[at] = lam, residual
                    finished[trial] |= residual <= tol
                if finished.any():
                    keep = ~finished
                    index, current = index[keep], current.select(keep)
                    solver.select(keep)
                    residuals = tuple(None if r is None else r[keep] for r in residuals)
                if index.numel() == 0:
                    break
                previous = solver.state()
                solver.iterate(residuals)
                iterations += 1
                broken = ~torch.stack(
                    [torch.isfinite(v).flatten(1).all(-1) for v in solver.state()]
                ).all(0)
                if broken.any():  # rounding broke the step: finish from the last iterate
                    solver.set_state(
                        tuple(
                            torch.where(broken.view(-1, 1), old, new)
                            for old, new in zip(previous, solver.state())
                        )
                    )
                    lam, residual = _best_multipliers(current, solver, broken, upper, final=True)
                    lam_active[index[broken]], residual_active[index[broken]] = lam, residual
                    keep = ~broken
                    index, current = index[keep], current.select(keep)
                    solver.select(keep)
                    if index.numel() == 0:
                        break
            lam_out[active] = lam_active
            residual_out[active] = residual_active
    lam_out = lam_out.to(reference.dtype)
    residual_out = residual_out.to(reference.dtype)
    # the primal point, differentiable in x̃ and G with λ* held constant
    unclipped = reference - _transpose_times(matrix, lam_out)
    x = torch.maximum(torch.minimum(unclipped, high), low)
    return x, lam_out, residual_out, iterations


def _single_constraint(problem: _Problem, upper: float) -> tuple[Tensor, Tensor]:
    """The best single-constraint solution ``λ = λ_k e_k``, and its natural residual.

    ``λ_k = [(g_kᵀx̃ − h_k)/(g_kᵀg_k)]⁺`` (Dalal et al. eq. 5, clipped to ``ρ``) for
    each ``k``; where one of these satisfies the KKT conditions of the whole problem
    (the other rows and the box hold at ``clip(x̃ − λ_k g_k)``), it is the solution.

    Returns:
        the multipliers ``[P, M]`` and their natural residual ``[P]``.
    """
    norm_sq = (problem.matrix * problem.matrix).sum(-1)  # [P, M]
    excess = _times(problem.matrix, problem.reference) - problem.offset
    lam_single = torch.where(
        norm_sq > 0, torch.relu(excess) / norm_sq.clamp_min(_TINY), torch.zeros_like(excess)
    ).clamp(max=upper)  # [P, M]
    candidates = torch.diag_embed(lam_single)  # [P, C, M], candidate C = M
    unclipped = problem.reference.unsqueeze(1) - lam_single.unsqueeze(-1) * problem.matrix
    x = torch.maximum(
        torch.minimum(unclipped, problem.high.unsqueeze(1)), problem.low.unsqueeze(1)
    )  # [P, C, D]
    grad = x @ problem.matrix.transpose(-1, -2) - problem.offset.unsqueeze(1)  # [P, C, M]
    residual = (candidates - (candidates + grad).clamp(0.0, upper)).abs().amax(-1)  # [P, C]
    best = residual.argmin(-1, keepdim=True)  # [P, 1]
    lam = candidates.gather(1, best.unsqueeze(-1).expand(-1, 1, candidates.shape[-1]))
    return lam.squeeze(1), residual.gather(1, best).squeeze(1)


def _num_active_sets(n_rows: int, n_dims: int, saturated: bool) -> int:
    """How many candidates :func:`_active_sets` lists (without building them)."""
    total = 0
    for n_fixed in range(n_dims + 1):
        sides = math.comb(n_dims, n_fixed) * 2**n_fixed
        for n_eq in range(min(n_dims - n_fixed, n_rows) + 1):
            total += sides * math.comb(n_rows, n_eq) * (2 ** (n_rows - n_eq) if saturated else 1)
    return total


@functools.lru_cache(maxsize=64)
def _active_sets(
    n_rows: int, n_dims: int, saturated: bool, device: torch.device
) -> tuple[Tensor, Tensor, Tensor]:
    """Every candidate active set of a box QP with ``M`` rows in ``D`` variables.

    The rows are those of ``G' = [G; I; −I]``, the ``M`` constraints followed by the
    upper and the lower bound of each coordinate. A candidate takes as equalities at
    most ``D`` of them, never both bounds of a coordinate (a basic dual solution has
    linearly independent active rows) and, when ``saturated``, puts any subset of the
    other constraint rows at ``λ = ρ`` (their slack positive).

    Returns:
        ``slots`` ``[C, D]`` int64, the equality rows padded with ``M + 2D`` (a zero
        row); ``padding`` ``[C, D, D]``, ones on the diagonal of the empty slots; and
        ``at_upper`` ``[C, M]`` bool.
    """
    n_total = n_rows + 2 * n_dims
    slots, at_upper = [], []
    for size in range(min(n_dims, n_total) + 1):
        for subset in itertools.combinations(range(n_total), size):
            coordinates = [k - n_rows for k in subset if k >= n_rows]
            if len({d % n_dims for d in coordinates}) < len(coordinates):
                continue  # both bounds of one coordinate
            rest = [k for k in range(n_rows) if k not in subset]
            for n_up in range(len(rest) + 1 if saturated else 1):
                for up in itertools.combinations(rest, n_up):
                    slots.append([*subset, *[n_total] * (n_dims - size)])
                    at_upper.append([k in up for k in range(n_rows)])
    slots_t = torch.tensor(slots, dtype=torch.long, device=device).view(-1, n_dims)
    padding = torch.diag_embed((slots_t == n_total).to(torch.float64))
    at_upper_t = torch.tensor(at_upper, dtype=torch.bool, device=device).view(-1, n_rows)
    return slots_t, padding, at_upper_t


def _solve_small(matrix: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """Gaussian elimination of a batch of small positive definite systems.

    Unrolled over the ``S`` pivots, so a batch of tiny systems costs ``O(S)`` tensor
    operations rather than one factorisation call per system.

    Args:
        matrix: ``[*, S, S]``, symmetric positive semi-definite.
        rhs: ``[*, S]``.

    Returns:
        the solution ``[*, S]`` and whether every pivot was clear of zero ``[*]``.
    """
    size = matrix.shape[-1]
    scale = matrix.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True).clamp_min(1.0)
    system = torch.cat([matrix, rhs.unsqueeze(-1)], dim=-1)  # [*, S, S + 1]
    pivots = []
    for i in range(size):
        pivots.append(system[..., i, i : i + 1])
        row = system[..., i, :] / pivots[-1]
        system = system - system[..., :, i : i + 1] * row.unsqueeze(-2)
        system[..., i, :] = row
    regular = (torch.cat(pivots, dim=-1) > 1e-12 * scale).all(-1)
    return system[..., :, size], regular


def _enumerate_active_sets(
    problem: _Problem, upper: float, saturated: bool
) -> tuple[Tensor, Tensor]:
    """The exact solution found by trying every active set (small ``M`` and ``D``).

    For each candidate of :func:`_active_sets`, with equality rows ``S`` of ``G'``
    and saturated rows ``U``, ``x = x̂ − G'_Sᵀν`` with ``x̂ = x̃ − ρ G_Uᵀ1`` and
    ``(G'_S G'_Sᵀ) ν = G'_S x̂ − h'_S``; its constraint multipliers ``λ`` (``ν`` on
    ``S``, ``ρ`` on ``U``) are scored by the natural residual at
    ``x(λ) = clip(x̃ − Gᵀλ)``. The QP being strictly convex, a candidate with a zero
    residual gives its unique solution, and a basic optimal dual solution is always
    among the candidates. Candidates with a singular system or an infinite bound
    among their equalities are skipped.

    Returns:
        the multipliers (of the best candidate) ``[P, M]`` and their natural residual
        ``[P]``.
    """
    matrix, offset = problem.matrix, problem.offset
    n_problems, n_rows, n_dims = matrix.shape
    slots, padding, at_upper = _active_sets(n_rows, n_dims, saturated, matrix.device)
    eye = torch.eye(n_dims, dtype=matrix.dtype, device=matrix.device).expand(n_problems, -1, -1)
    extended = torch.cat([matrix, eye, -eye, matrix.new_zeros(n_problems, 1, n_dims)], dim=1)
    extended_offset = torch.cat(
        [offset, problem.high, -problem.low, offset.new_zeros(n_problems, 1)], dim=1
    )
    rows, rows_offset = extended[:, slots], extended_offset[:, slots]  # [P, C, S, D], [P, C, S]
    fixed = torch.where(at_upper, upper, 0.0).to(matrix.dtype)  # [C, M]
    moved = problem.reference.unsqueeze(1) - fixed @ matrix  # [P, C, D], x̂
    gram = rows @ rows.transpose(-1, -2) + padding.to(matrix.dtype)  # [P, C, S, S]
    usable = torch.isfinite(rows_offset).all(-1)  # [P, C]
    excess = (rows @ moved.unsqueeze(-1)).squeeze(-1) - rows_offset
    solution, regular = _solve_small(gram, torch.where(usable.unsqueeze(-1), excess, 0.0))
    usable &= regular
    multipliers = solution.new_zeros(n_problems, slots.shape[0], n_rows + 2 * n_dims + 1)
    multipliers = multipliers.scatter(-1, slots.expand(n_problems, -1, -1), solution)
    lam = (multipliers[..., :n_rows] + fixed).clamp(0.0, upper)  # [P, C, M]
    lam = torch.where(usable.unsqueeze(-1), lam, 0.0)
    x = problem.reference.unsqueeze(1) - lam @ matrix
    x = torch.clamp(x, problem.low.unsqueeze(1), problem.high.unsqueeze(1))
    grad = x @ matrix.transpose(-1, -2) - offset.unsqueeze(1)  # [P, C, M]
    residual = (lam - (lam + grad).clamp(0.0, upper)).abs().amax(-1)  # [P, C]
    residual = torch.where(usable, residual, math.inf)
    best_residual, best = residual.min(-1)  # [P]
    lam = lam[torch.arange(n_problems, device=matrix.device), best]
    return lam, best_residual


def _solve_by_enumeration(
    problem: _Problem, upper: float, saturated: bool
) -> tuple[Tensor, Tensor] | None:
    """:func:`_enumerate_active_sets` on the rows that can bind, for small working sets.

    A row with ``max_{low ≤ x ≤ high} g_kᵀx < h_k`` holds strictly at every point of
    the box, so its multiplier is zero: such rows are moved behind the others and
    left out, the candidates being those of the largest number ``m`` of rows that
    can bind in one problem.

    Returns:
        the multipliers ``[P, M]`` and their natural residual ``[P]``, or ``None``
        when the problems have more than ``_ENUMERATION_BUDGET`` candidates in all
        (the interior-point method is then cheaper per problem).
    """
    matrix, (n_problems, _, n_dims) = problem.matrix, problem.matrix.shape
    high, low = problem.high.unsqueeze(-2), problem.low.unsqueeze(-2)
    reach = torch.where(matrix > 0, matrix * high, torch.where(matrix < 0, matrix * low, 0.0))
    can_bind = reach.sum(-1) >= problem.offset  # [P, M]
    n_rows = int(can_bind.sum(-1).max())
    if n_rows == 0:
        lam = torch.zeros_like(problem.offset)
        return lam, problem.residual(lam, upper)
    if n_problems * _num_active_sets(n_rows, n_dims, saturated) > _ENUMERATION_BUDGET:
        return None
    if n_rows == problem.offset.shape[-1]:
        return _enumerate_active_sets(problem, upper, saturated)
    order = torch.argsort(can_bind.to(torch.int8), dim=-1, descending=True, stable=True)
    order = order[:, :n_rows]  # [P, m], the rows that can bind first
    reduced = problem._replace(
        matrix=matrix.gather(1, order.unsqueeze(-1).expand(-1, -1, n_dims)),
        offset=problem.offset.gather(1, order),
    )
    lam, residual = _enumerate_active_sets(reduced, upper, saturated)
    return torch.zeros_like(problem.offset).scatter(1, order, lam), residual


def _best_multipliers(
    problem: _Problem, solver: _InteriorPoint, rows: Tensor, upper: float, final: bool
) -> tuple[Tensor, Tensor]:
    """The best of the interior-point multipliers and their polished active sets.

    The active set read off the interior point (:meth:`_InteriorPoint.active_set`)
    is solved exactly (:meth:`_Problem.polish`); when ``final``, so is the one read
    off ``x̃ − Gᵀλ``. The candidate with the smallest natural residual is kept.

    Args:
        problem: the QPs of the solver's working set.
        solver: the interior-point solver.
        rows: boolean mask of the working-set samples to evaluate.
        upper: ``ρ`` (``inf`` for hard constraints).
        final: also try the second active set.

    Returns:
        the multipliers and their natural residual, ``[p, M]`` and ``[p]``.
    """
    problem = problem.select(rows)
    n_rows = problem.offset.shape[-1]
    lam = solver.y[rows, :n_rows].clamp(0.0, upper)
    best, best_residual = lam, problem.residual(lam, upper)
    rounded, box_side = solver.active_set(rows)
    candidates = [problem.polish(rounded, upper, box_side)]
    if final:
        candidates.append(problem.polish(rounded, upper))
    for candidate in candidates:
        residual = problem.residual(candidate, upper)
        better = residual < best_residual
        best = torch.where(better.unsqueeze(-1), candidate, best)
        best_residual = torch.where(better, residual, best_residual)
    return best, best_residual


def _flatten_lead(tensor: Tensor, n_trailing: int) -> Tensor:
    """Merge all but the last ``n_trailing`` dims into one (also for empty tensors)."""
    split = tensor.dim() - n_trailing
    return tensor.reshape(math.prod(tensor.shape[:split]), *tensor.shape[split:])


# -------------------------------------------------------------------------- per agent


def qp_projection(
    action: Tensor,
    constraint: Tensor,
    grad: Tensor,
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
    Sheebaelhamd et al. 2021, always feasible). See :func:`solve_box_qp`.

    Args:
        action: ``ã``, ``[*, A]``.
        constraint: ``c``, ``[*, K]``.
        grad: ``g``, ``[*, K, A]``.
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
    _check_no_nan("grad", grad)
    _check_per_agent_shapes(action, constraint, grad)
    offset = _offsets(constraint, threshold)
    low_t, high_t = _bounds(low, high, action)
    lead = action.shape[:-1]
    x, lam, residual, iterations = solve_box_qp(
        _flatten_lead(action, 1),
        _flatten_lead(grad, 2),
        _flatten_lead(offset, 1),
        _flatten_lead(low_t, 1),
        _flatten_lead(high_t, 1),
        rho=rho if soft else None,
        tol=tol,
        max_iter=max_iter,
    )
    safe_action = x.reshape(action.shape)
    violation = _violation(safe_action, grad, offset)
    return ProjectionResult(
        action=safe_action,
        multipliers=lam.reshape(constraint.shape),
        violation=violation,
        feasible=violation <= tol,
        residual=residual.reshape(lead),
        iterations=iterations,
    )


# ------------------------------------------------------------------------------ joint


def joint_constraint_matrix(grad: Tensor, partner: Tensor, partner_grad: Tensor) -> Tensor:
    """Dense constraint matrix of the joint action of ``N`` agents.

    Row ``i·K + k`` holds constraint ``k`` of agent ``i``: ``grad[i, k]`` in agent
    ``i``'s block of columns and ``partner_grad[i, k]`` in the block of agent
    ``partner[i, k]`` (nothing where the partner is ``-1``). The matrix is sized
    from the number of agents and constraints, ``[*, N·K, N·A]``.

    Args:
        grad: ``∂c_ik/∂a_i``, ``[*, N, K, A]``.
        partner: partner index in ``[-1, N)``, ``[*, N, K]`` int64.
        partner_grad: ``∂c_ik/∂a_partner``, ``[*, N, K, A]``.

    Returns:
        the matrix ``[*, N·K, N·A]``.
    """
    *lead, n_agents, n_constraints, n_actions = grad.shape
    eye = torch.eye(n_agents, dtype=grad.dtype, device=grad.device)  # [N, N]
    own = eye[:, None, :, None] * grad.unsqueeze(-2)  # [*, N, K, N, A]
    has_partner = partner >= 0
    partner_onehot = torch.nn.functional.one_hot(
        partner.clamp_min(0), n_agents
    ) * has_partner.unsqueeze(-1)  # [*, N, K, N]
    coupled = partner_onehot.to(grad.dtype).unsqueeze(-1) * partner_grad.unsqueeze(-2)
    return (own + coupled).reshape(*lead, n_agents * n_constraints, n_agents * n_actions)


def joint_projection(
    action: Tensor,
    constraint: Tensor,
    grad: Tensor,
    partner: Tensor,
    partner_grad: Tensor | None = None,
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
    (``-1``: none, e.g. obstacles or walls) and ``g'`` its sensitivity (``-g`` by
    default, as for a pair distance ``‖q_i − q_j‖``). The QP has ``N·A`` variables
    and ``N·K`` rows (:func:`joint_constraint_matrix`), so it works for any number
    of agents; the same pair seen by both agents gives two identical rows, which is
    harmless. Compared with per-agent projections, the agents share the correction
    of a pair constraint instead of each making all of it.

    Args:
        action: ``ã``, ``[*, N, A]``.
        constraint: ``c``, ``[*, N, K]``.
        grad: ``∂c_ik/∂a_i``, ``[*, N, K, A]``.
        partner: ``[*, N, K]`` integer, in ``[-1, N)``, not the agent itself.
        partner_grad: ``∂c_ik/∂a_j``, ``[*, N, K, A]``; ``None`` for ``-grad``.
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
    _check_no_nan("action", action)
    _check_no_nan("constraint", constraint, allow_inf=True)
    _check_no_nan("grad", grad)
    if action.dim() < 2:
        raise ValueError(
            f"action has shape {tuple(action.shape)}, expected [*, N, A] for the joint projection"
        )
    *lead, n_agents, n_actions = action.shape
    n_constraints = constraint.shape[-1] if constraint.dim() else 0
    expected_c = (*lead, n_agents, n_constraints)
    expected_g = (*expected_c, n_actions)
    if tuple(constraint.shape) != expected_c or tuple(grad.shape) != expected_g:
        raise ValueError(
            "shape mismatch: expected action [*, N, A], constraint [*, N, K], grad "
            f"[*, N, K, A], got action {tuple(action.shape)}, constraint "
            f"{tuple(constraint.shape)}, grad {tuple(grad.shape)} (expected grad {expected_g})"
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
    if partner_grad is None:
        partner_grad = -grad
    else:
        _check_no_nan("partner_grad", partner_grad)
        if tuple(partner_grad.shape) != expected_g:
            raise ValueError(
                f"partner_grad has shape {tuple(partner_grad.shape)}, expected [*, N, K, A] "
                f"= {expected_g}"
            )
    offset = _offsets(constraint, threshold)  # [*, N, K]
    low_t, high_t = _bounds(low, high, action)
    n_envs = math.prod(lead)
    flat_matrix = joint_constraint_matrix(grad, partner, partner_grad).reshape(
        n_envs, n_agents * n_constraints, n_agents * n_actions
    )  # [E, NK, NA]
    x, lam, residual, iterations = solve_box_qp(
        action.reshape(n_envs, n_agents * n_actions),
        flat_matrix,
        offset.reshape(n_envs, n_agents * n_constraints),
        low_t.reshape(n_envs, n_agents * n_actions),
        high_t.reshape(n_envs, n_agents * n_actions),
        rho=rho if soft else None,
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
