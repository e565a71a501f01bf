"""TorchRL losses."""

from torchrl_safe_marl.objectives.maddpg import MADDPGLoss

__all__ = ["MADDPGLoss"]
