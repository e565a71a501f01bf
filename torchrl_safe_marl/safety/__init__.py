"""Safety layer: constraint models, batched projections, the policy module and env transform."""

from torchrl_safe_marl.safety.constraint_model import (
    AnalyticConstraintModel,
    ConstraintModelConfig,
    LearnedConstraintModel,
)
from torchrl_safe_marl.safety.layer import SOLVERS, SafetyLayer, SafetyTransform
from torchrl_safe_marl.safety.pretrain import FitReport, collect_transitions, fit_constraint_model
from torchrl_safe_marl.safety.projection import (
    ProjectionResult,
    closed_form_projection,
    joint_constraint_matrix,
    joint_projection,
    qp_projection,
)
from torchrl_safe_marl.safety.qp import solve_box_qp

# ``safety.model``: the env's constraint jacobian (AnalyticConstraintModel) or Dalal et al.'s
# g(o; w_k) (LearnedConstraintModel)
SAFETY_MODELS = ("analytic", "learned")

__all__ = [
    "SAFETY_MODELS",
    "SOLVERS",
    "AnalyticConstraintModel",
    "ConstraintModelConfig",
    "FitReport",
    "LearnedConstraintModel",
    "ProjectionResult",
    "SafetyLayer",
    "SafetyTransform",
    "closed_form_projection",
    "collect_transitions",
    "fit_constraint_model",
    "joint_constraint_matrix",
    "joint_projection",
    "qp_projection",
    "solve_box_qp",
]
