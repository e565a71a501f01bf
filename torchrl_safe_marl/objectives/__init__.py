"""TorchRL losses and target updaters."""

from torchrl_safe_marl.objectives.maddpg import MADDPGLoss
from torchrl_safe_marl.objectives.soft_update import FusedSoftUpdate

__all__ = ["FusedSoftUpdate", "MADDPGLoss"]
