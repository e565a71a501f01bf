"""A batched interior-point method for the box QPs too many to enumerate.

Mehrotra's predictor–corrector method (Nocedal & Wright, *Numerical Optimization*,
2nd ed., algorithm 16.4) costs a few ``D × D`` batched factorisations per iteration
whatever the number of rows, so it takes the working sets whose active sets are too
many to try (:mod:`~torchrl_safe_marl.safety.qp.active_sets`). Its iterates only
approach the solution: the active set they identify is solved exactly
(:meth:`_Problem.polish`) and kept where that lowers the natural residual.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchrl_safe_marl.safety.qp.problem import _TINY, _Problem, _times, _transpose_times

_DIVERGED = 1e10  # multipliers beyond this: an infeasible hard problem
_POLISH_BELOW = 1e-3  # complementarity below which the active set is read off

_Residuals = tuple[Tensor, Tensor, Tensor | None, Tensor]  # dual, primal, slack, μ
_Variables = tuple[Tensor, Tensor, Tensor, Tensor, Tensor]  # (x, s, y, ε, z) or a step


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
        # the slack multipliers ρ − y of the soft rows; the rows without a slack keep
        # one (ρ − 1 there would be 0 for ρ = 1 and make the first μ NaN)
        z0 = torch.where(self.slack_rows > 0, upper - y0, ones) if self.soft else ones
        self.x = torch.maximum(torch.minimum(problem.reference, problem.high), problem.low)
        self.s, self.y = 1.0 / y0, y0
        self.eps, self.z = 1.0 / z0, z0

    def select(self, keep: Tensor) -> None:
        for name in self._FIELDS:
            setattr(self, name, getattr(self, name)[keep])

    def state(self) -> _Variables:
        return self.x, self.s, self.y, self.eps, self.z

    def set_state(self, state: _Variables) -> None:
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

    def residuals(self) -> _Residuals:
        """Dual, primal and slack residuals and the complementarity ``μ``."""
        r_dual = -(self.x - self.reference + self._rows_transpose(self.y))
        r_primal = -(self._rows(self.x) - self.slack_rows * self.eps + self.s - self.offset)
        r_slack = self.slack_rows * (self.upper - self.y - self.z) if self.soft else None
        products = self.live * self.s * self.y + self.slack_rows * self.eps * self.z
        return r_dual, r_primal, r_slack, products.sum(-1) / self.n_pairs

    def _direction(
        self, residuals: _Residuals, factor: Tensor, weight: Tensor, r_sy: Tensor, r_ez: Tensor
    ) -> _Variables:
        """The step solving the Newton system with complementarity targets ``r_sy``, ``r_ez``."""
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

    def _max_step(self, step: _Variables) -> Tensor:
        """Largest ``α ≤ 1`` keeping ``s, y, ε, z`` non-negative, ``[P]``."""
        _, ds, dy, deps, dz = step
        values = torch.cat([self.s, self.y, self.eps, self.z], -1)
        deltas = torch.cat([ds, dy, deps, dz], -1)
        ratio = torch.where(deltas < 0, values / (-deltas).clamp_min(_TINY), math.inf)
        return ratio.amin(-1).clamp(max=1.0)

    def _mu_after(self, step: _Variables, alpha: Tensor) -> Tensor:
        """The complementarity ``μ`` after the step ``α·step``, ``[P]``."""
        _, ds, dy, deps, dz = step
        a = alpha.unsqueeze(-1)
        products = self.live * (self.s + a * ds) * (self.y + a * dy)
        if self.soft:
            products = products + self.slack_rows * (self.eps + a * deps) * (self.z + a * dz)
        return products.sum(-1) / self.n_pairs

    def iterate(self, residuals: _Residuals) -> None:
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


def _solve_interior_point(
    problem: _Problem, upper: float, tol: float, max_iter: int
) -> tuple[Tensor, Tensor, int]:
    """Run :class:`_InteriorPoint` on ``problem`` until every sample is solved.

    A sample leaves the working set once its polished multipliers
    (:func:`_best_multipliers`) have a natural residual below ``tol``, its
    multipliers diverge, or ``max_iter`` iterations have run; a step that rounding
    makes non-finite ends its samples at the last finite iterate.

    Args:
        problem: the QPs, in float64.
        upper: ``ρ`` (``inf`` for hard constraints).
        tol: tolerance on the natural residual.
        max_iter: cap on the iterations.

    Returns:
        the multipliers ``[P, M]``, their natural residual ``[P]`` and the number of
        iterations run.
    """
    n_rows = problem.offset.shape[-1]
    current = problem  # the QPs still being solved
    solver = _InteriorPoint(current, upper)
    lam_out = torch.zeros_like(current.offset)
    residual_out = torch.full_like(current.offset[:, 0], math.inf)
    index = torch.arange(current.offset.shape[0], device=current.offset.device)
    iterations = 0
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
            lam_out[at], residual_out[at] = lam, residual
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
        broken = ~torch.stack([torch.isfinite(v).flatten(1).all(-1) for v in solver.state()]).all(0)
        if broken.any():  # rounding broke the step: finish from the last iterate
            solver.set_state(
                tuple(
                    torch.where(broken.view(-1, 1), old, new)
                    for old, new in zip(previous, solver.state())
                )
            )
            lam, residual = _best_multipliers(current, solver, broken, upper, final=True)
            lam_out[index[broken]], residual_out[index[broken]] = lam, residual
            keep = ~broken
            index, current = index[keep], current.select(keep)
            solver.select(keep)
            if index.numel() == 0:
                break
    return lam_out, residual_out, iterations
