"""The batched box QP the exact safety projections reduce to.

The exact projections of :mod:`~torchrl_safe_marl.safety.projection` (Dalal et al.
eq. 4 with the action box, and the joint projection of all agents) are all

    min_x ½‖x − x̃‖² [+ ρ Σ_k ε_k]   s.t.   Gx ≤ h [+ ε],  ε ≥ 0,  low ≤ x ≤ high,

batched over problems, without per-sample Python loops or external solvers. One
module a concept:

* :mod:`~torchrl_safe_marl.safety.qp.problem`: the problem, its dual and natural
  residual, the exact solve of one active set, and the checked inputs;
* :mod:`~torchrl_safe_marl.safety.qp.active_sets`: the exact solution of small
  problems by trying every active set at once;
* :mod:`~torchrl_safe_marl.safety.qp.interior_point`: Mehrotra's interior-point
  method for the others;
* :mod:`~torchrl_safe_marl.safety.qp.driver`: :func:`solve_box_qp`, which picks
  between them sample by sample.
"""

from torchrl_safe_marl.safety.qp.driver import solve_box_qp

__all__ = ["solve_box_qp"]
