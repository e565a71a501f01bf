"""Safety layer: constraint models, batched projections, the policy module and env transform."""

from torchrl_safe_marl.safety.projection import (
    ProjectionResult,
    closed_form_projection,
    joint_constraint_matrix,
    joint_projection,
    qp_projection,
    solve_box_qp,
)

__all__ = [
    "ProjectionResult",
    "closed_form_projection",
    "joint_constraint_matrix",
    "joint_projection",
    "qp_projection",
    "solve_box_qp",
]
