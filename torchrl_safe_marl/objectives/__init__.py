"""TorchRL losses, target updaters and the Lagrange multiplier of constrained training."""

from torchrl_safe_marl.objectives.lagrange_multiplier import UPDATE_RULES, LagrangeMultiplier
from torchrl_safe_marl.objectives.maddpg import MADDPGLoss
from torchrl_safe_marl.objectives.maddpg_lagrangian import MADDPGLagrangianLoss
from torchrl_safe_marl.objectives.multi_group_maddpg import MultiGroupMADDPGLoss
from torchrl_safe_marl.objectives.soft_update import FusedSoftUpdate, TargetUpdates

__all__ = [
    "UPDATE_RULES",
    "FusedSoftUpdate",
    "LagrangeMultiplier",
    "MADDPGLagrangianLoss",
    "MADDPGLoss",
    "MultiGroupMADDPGLoss",
    "TargetUpdates",
]
