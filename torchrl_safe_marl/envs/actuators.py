"""Torch twins of the scenarios' action-to-force maps, for analytic constraint models.

Our constraints are written so that their next value is linear in the control force
``F`` (see :mod:`.scenarios.constraints`): ``c(s') ≈ c(s) + J_F·F`` with
``J_F = ∂c(s')/∂F`` published by the env. Where the force is a multiple of the action
the env also publishes ``∂c/∂a`` itself; where it is not (the UAV's thrust pointed by
pitch and yaw), the safety layer needs the force map and its jacobian at the point it
linearizes at, ``ã``:

    c(s') ≈ c(s) + J_F·F(ã) + J_F·∂F/∂a(ã)·(a − ã).

An :class:`Actuator` gives ``F(a)`` and ``∂F/∂a(a)`` on batched torch actions.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["Actuator", "ThrustActuator"]


class Actuator(nn.Module):
    """An agent's control force as a function of its action, ``F(a)``, in torch.

    Subclasses implement :meth:`force` and :meth:`jacobian`; both take actions
    ``[*, A]`` and are differentiable.
    """

    def force(self, action: Tensor) -> Tensor:
        """``F(a)``, ``[*, D]``."""
        raise NotImplementedError

    def jacobian(self, action: Tensor) -> Tensor:
        """``∂F/∂a`` at ``a``, ``[*, D, A]``."""
        raise NotImplementedError


class ThrustActuator(Actuator):
    """A thrust of constant magnitude pointed by pitch and yaw (seed 000's UAV).

    With ``θ = a_pitch·π/2`` and ``ψ = a_yaw·π``::

        F = accel · (cos θ cos ψ, cos θ sin ψ, sin θ)
        ∂F/∂a_pitch = accel·π/2 · (−sin θ cos ψ, −sin θ sin ψ, cos θ)
        ∂F/∂a_yaw   = accel·π   · (−cos θ sin ψ,  cos θ cos ψ, 0)

    Args:
        accel: thrust per unit mass.

    Examples:
        >>> actuator = ThrustActuator(accel=2.0)
        >>> actuator.force(torch.tensor([[0.0, 0.0], [0.0, 0.5]])).round(decimals=4)
        tensor([[2., 0., 0.],
                [-0., 2., 0.]])
        >>> actuator.jacobian(torch.zeros(1, 2)).shape
        torch.Size([1, 3, 2])
    """

    def __init__(self, accel: float) -> None:
        super().__init__()
        self.accel = float(accel)

    def extra_repr(self) -> str:
        return f"accel={self.accel}"

    def force(self, action: Tensor) -> Tensor:
        pitch, yaw = action[..., 0] * (math.pi / 2), action[..., 1] * math.pi  # θ, ψ [*]
        cos_pitch = torch.cos(pitch)
        direction = (cos_pitch * torch.cos(yaw), cos_pitch * torch.sin(yaw), torch.sin(pitch))
        return self.accel * torch.stack(direction, dim=-1)

    def jacobian(self, action: Tensor) -> Tensor:
        pitch, yaw = action[..., 0] * (math.pi / 2), action[..., 1] * math.pi
        sin_p, cos_p, sin_y, cos_y = pitch.sin(), pitch.cos(), yaw.sin(), yaw.cos()
        d_pitch = (math.pi / 2) * torch.stack((-sin_p * cos_y, -sin_p * sin_y, cos_p), dim=-1)
        d_yaw = math.pi * torch.stack((-cos_p * sin_y, cos_p * cos_y, torch.zeros_like(yaw)), -1)
        return self.accel * torch.stack((d_pitch, d_yaw), dim=-1)  # [*, 3, 2]
