"""The driver of the box QP: the cheapest exact answer for each sample of a batch.

:func:`solve_box_qp` solves ``min ½‖x − x̃‖² [+ ρ Σ ε] s.t. Gx ≤ h [+ ε], ε ≥ 0,
low ≤ x ≤ high`` (Dalal et al. eq. 4 with the action box; the slack is Sheebaelhamd
et al.'s). Most agents of a step have no active constraint, and the rest are few, so
it tries, in order: ``λ = 0``; for large working sets, Dalal's single-constraint
multipliers; for small ones, every active set
(:mod:`~torchrl_safe_marl.safety.qp.active_sets`), first without and then with
multipliers at ``ρ``; and for what is left the interior-point method
(:mod:`~torchrl_safe_marl.safety.qp.interior_point`). Each stage keeps the samples it
solves, so the cost follows the agents whose constraints are active, and a call on
one env step runs a fixed, small number of tensor operations.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch
from torch import Tensor

from torchrl_safe_marl.safety.qp.active_sets import (
    _single_constraint,
    _solve_by_enumeration,
    _within_budget,
)
from torchrl_safe_marl.safety.qp.interior_point import _solve_interior_point
from torchrl_safe_marl.safety.qp.problem import _Problem, _transpose_times

__all__ = ["DEFAULT_MAX_ITER", "DEFAULT_TOL", "solve_box_qp"]

DEFAULT_TOL = 1e-5
DEFAULT_MAX_ITER = 100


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
    all), every active set is tried at once, else Dalal's single-constraint
    multipliers first (both in :mod:`~torchrl_safe_marl.safety.qp.active_sets`); each
    stage keeps the samples it solves. What remains goes through the batched
    interior-point method (:mod:`~torchrl_safe_marl.safety.qp.interior_point`,
    computed in float64), whose identified active sets are solved exactly. Every
    candidate is scored by the natural residual of the dual ``max_{0 ≤ λ ≤ ρ} d(λ)``,
    ``d(λ) = min_{low ≤ x ≤ high} ½‖x − x̃‖² + λᵀ(Gx − h)``. The returned point is
    ``x(λ) = clip(x̃ − Gᵀλ)``, so stationarity with the box multipliers
    ``μ = x̃ − Gᵀλ − x`` holds exactly, and the residual returned is that natural
    residual (constraint units).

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
    _check_options(rho, max_iter)
    upper = math.inf if rho is None else float(rho)
    with torch.no_grad(), _one_thread():
        problem = _Problem(
            *(t.detach().to(torch.float64) for t in (reference, matrix, offset, low, high))
        )
        lam, residual, iterations = _solve_multipliers(problem, upper, tol, max_iter)
    lam = lam.to(reference.dtype)
    residual = residual.to(reference.dtype)
    return _primal_point(reference, matrix, low, high, lam), lam, residual, iterations


def _check_options(rho: float | None, max_iter: int) -> None:
    """Raise ``ValueError`` for a non-positive ``rho`` or a negative ``max_iter``."""
    if rho is not None and not rho > 0:
        raise ValueError(f"rho must be positive, got {rho}")
    if max_iter < 0:
        raise ValueError(f"max_iter must be non-negative, got {max_iter}")


def _solve_multipliers(
    problem: _Problem, upper: float, tol: float, max_iter: int
) -> tuple[Tensor, Tensor, int]:
    """The multipliers ``λ`` ``[P, M]``, their natural residuals ``[P]`` and the
    interior-point iterations, each stage keeping the samples it solves (float64)."""
    num_problems, n_rows = problem.matrix.shape[0], problem.matrix.shape[1]
    iterations = 0
    lam_out = problem.offset.new_zeros(num_problems, n_rows)
    residual_out = problem.residual(lam_out, upper)
    active = torch.nonzero(residual_out > 0).squeeze(-1)  # any constraint violated
    if not _within_budget(active.numel(), n_rows, problem.reference.shape[-1], False):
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
        lam, residual, iterations = _solve_interior_point(
            problem.select(active), upper, tol, max_iter
        )
        lam_out[active], residual_out[active] = lam, residual
    return lam_out, residual_out, iterations


def _primal_point(
    reference: Tensor, matrix: Tensor, low: Tensor, high: Tensor, lam: Tensor
) -> Tensor:
    """``x(λ) = clip(x̃ − Gᵀλ)`` ``[P, D]``, differentiable in ``x̃`` and ``G`` with ``λ``
    held constant."""
    unclipped = reference - _transpose_times(matrix, lam)
    return torch.maximum(torch.minimum(unclipped, high), low)
