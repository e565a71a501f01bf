"""The box QP behind the exact projections, its residuals and its checked inputs.

A batch of ``P`` problems

    min_x ½‖x − x̃‖²   s.t.   Gx ≤ h,   low ≤ x ≤ high

(Dalal et al. eq. 4 with the action box, ``h = C − c``) is held as a :class:`_Problem`.
With the box kept in the primal its dual is

    d(λ) = min_{low ≤ x ≤ high} ½‖x − x̃‖² + λᵀ(Gx − h),   x(λ) = clip(x̃ − Gᵀλ, low, high),

maximised over ``0 ≤ λ ≤ ρ`` (``ρ = inf`` for hard constraints, finite for the ℓ1
slack of soft ones). Every solver of this package returns multipliers ``λ`` and is
judged by the same natural residual ``‖λ − Π_[0,ρ](λ + ∇d(λ))‖_∞``,
``∇d(λ) = G x(λ) − h``; the helpers below build ``h`` and the box from a projection's
arguments, checked, and measure the violation the projections report.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

_TINY = 1e-200  # smallest divisor of the solvers' ratios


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


# ------------------------------------------------------------ the projections' inputs


def _check_no_nan(name: str, tensor: Tensor, allow_inf: bool = False) -> None:
    """Raise, naming the argument, unless ``tensor`` is a tensor free of NaN (and inf)."""
    if not torch.is_tensor(tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if allow_inf:
        if torch.isnan(tensor).any():
            raise ValueError(f"{name} contains NaN")
    elif not torch.isfinite(tensor).all():
        kind = "NaN" if torch.isnan(tensor).any() else "inf"
        raise ValueError(f"{name} contains {kind}")


def _as_tensor(value: float | Tensor, like: Tensor) -> Tensor:
    """``value`` as a tensor of ``like``'s dtype and device."""
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _broadcast_or_raise(name: str, tensor: Tensor, shape: torch.Size, expected: str) -> Tensor:
    """``tensor`` expanded to ``shape``, or a ``ValueError`` naming the expected shape."""
    try:
        return tensor.expand(shape) if tensor.shape != shape else tensor
    except RuntimeError:
        raise ValueError(
            f"{name} has shape {tuple(tensor.shape)}, expected a shape broadcastable to "
            f"{expected} = {tuple(shape)}"
        ) from None


def _bounds(
    low: float | Tensor | None, high: float | Tensor | None, action: Tensor
) -> tuple[Tensor, Tensor]:
    """The box ``low ≤ a ≤ high`` expanded to the action's shape (``None``: unbounded), checked."""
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


def _violation(action: Tensor, jacobian: Tensor, offset: Tensor) -> Tensor:
    """``max_k [g_kᵀa − h_k]⁺`` per problem (0 when ``K = 0``)."""
    excess = (jacobian * action.unsqueeze(-2)).sum(-1) - offset  # [*, K]
    if excess.shape[-1] == 0:
        return excess.new_zeros(excess.shape[:-1])
    return torch.relu(excess).amax(-1)
