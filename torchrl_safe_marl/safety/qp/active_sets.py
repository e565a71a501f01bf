"""Exact solutions of small box QPs by trying their active sets, all at once.

An env step's working set is a few agents with a few active constraints in a small
action dimension. For those the box QP (:mod:`~torchrl_safe_marl.safety.qp.problem`)
is solved exactly by listing every candidate active set of the rows
``G' = [G; I; −I]`` (constraints, upper and lower bounds), solving each one's
equalities ``(G'_S G'_Sᵀ) ν = G'_S x̂ − h'_S`` in a batch, and keeping the candidate
with the smallest natural residual: the QP being strictly convex, a zero residual
certifies the unique solution. The one-constraint candidates ``λ = λ_k e_k`` are
Dalal et al.'s eq. 5 (clipped to ``ρ``), which large working sets try first. Each
stage runs a fixed number of tensor operations, however many problems it holds.
"""

from __future__ import annotations

import functools
import itertools
import math

import torch
from torch import Tensor

from torchrl_safe_marl.safety.qp.problem import _TINY, _Problem, _times

_ENUMERATION_BUDGET = 1 << 13  # candidate active sets tried at once, over all problems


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
    dual_grad = x @ problem.matrix.transpose(-1, -2) - problem.offset.unsqueeze(1)  # [P, C, M]
    residual = (candidates - (candidates + dual_grad).clamp(0.0, upper)).abs().amax(-1)  # [P, C]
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


def _within_budget(n_problems: int, n_rows: int, n_dims: int, saturated: bool) -> bool:
    """Whether ``n_problems`` problems have at most ``_ENUMERATION_BUDGET`` candidates in all."""
    return n_problems * _num_active_sets(n_rows, n_dims, saturated) <= _ENUMERATION_BUDGET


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
    dual_grad = x @ matrix.transpose(-1, -2) - offset.unsqueeze(1)  # [P, C, M]
    residual = (lam - (lam + dual_grad).clamp(0.0, upper)).abs().amax(-1)  # [P, C]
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
    if not _within_budget(n_problems, n_rows, n_dims, saturated):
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
