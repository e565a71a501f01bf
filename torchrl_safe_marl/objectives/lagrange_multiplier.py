"""The Lagrange multiplier λ ≥ 0 of a constrained MDP, updated from measured cost returns.

A CMDP maximises the return J_r(π) subject to the cost return J_c(π) ≤ d. Its
Lagrangian relaxation ``max_π min_{λ≥0} J_r(π) − λ (J_c(π) − d)`` is solved by
gradient steps on π and dual steps on λ (Altman 1999; Ray et al. 2019):

* ``"dual_ascent"``: λ ← max(0, λ + η (Ĵ_c − d)), with Ĵ_c the mean cost return of
  the episodes just collected;
* ``"pid"`` (Stooke et al. 2020, "Responsive Safety in RL by PID Lagrangian
  Methods", as OmniSafe's ``PIDLagrangian``): with the error δ = Ĵ_c − d,

      I ← max(0, I + K_i δ),   P = EMA(δ),   D = max(0, EMA(Ĵ_c) − EMA(Ĵ_c) of ``d_delay`` updates ago),
      λ = min(λ_max, max(0, K_p P + I + K_d D)),

  which damps the oscillations of plain dual ascent (its integral term alone).
"""

from __future__ import annotations

import torch
from torch import nn

UPDATE_RULES = ("dual_ascent", "pid")


class LagrangeMultiplier(nn.Module):
    """λ as a buffer (saved in the state dict), and its update rule.

    Args:
        cost_limit: the bound d on the cost return per episode.
        rule: ``"dual_ascent"`` or ``"pid"`` (see the module docstring).
        initial_value: λ at the start (≥ 0).
        lr: the dual step size η of ``"dual_ascent"``.
        kp, ki, kd: the PID gains of ``"pid"``.
        ema_alpha: smoothing of P and D in ``"pid"`` (0: none).
        d_delay: updates between the two smoothed costs whose rise D is.
        max_value: λ_max, an upper bound on λ for either rule.

    Examples:
        >>> multiplier = LagrangeMultiplier(cost_limit=1.0, lr=0.5)
        >>> multiplier.update(3.0)  # cost above the limit: λ rises
        1.0
        >>> multiplier.update(0.0)  # below it: λ falls, never under 0
        0.5
        >>> multiplier.update(0.0)
        0.0
    """

    def __init__(
        self,
        cost_limit: float,
        rule: str = "dual_ascent",
        initial_value: float = 0.0,
        lr: float = 0.05,
        kp: float = 0.1,
        ki: float = 0.01,
        kd: float = 0.01,
        ema_alpha: float = 0.95,
        d_delay: int = 10,
        max_value: float = 100.0,
    ) -> None:
        super().__init__()
        if rule not in UPDATE_RULES:
            raise ValueError(f"unknown Lagrange multiplier rule {rule!r}; known: {UPDATE_RULES}")
        if cost_limit < 0:
            raise ValueError(f"cost_limit must be ≥ 0, got {cost_limit}")
        if initial_value < 0:
            raise ValueError(f"the initial Lagrange multiplier must be ≥ 0, got {initial_value}")
        if d_delay < 1:
            raise ValueError(f"d_delay must be at least 1, got {d_delay}")
        self.cost_limit = float(cost_limit)
        self.rule = rule
        self.lr, self.kp, self.ki, self.kd = float(lr), float(kp), float(ki), float(kd)
        self.ema_alpha = float(ema_alpha)
        self.max_value = float(max_value)
        self.register_buffer("value", torch.tensor(float(initial_value)))
        # PID state: integral, smoothed error, smoothed cost and its last d_delay values
        self.register_buffer("integral", torch.tensor(0.0))
        self.register_buffer("smoothed_error", torch.tensor(0.0))
        self.register_buffer("smoothed_costs", torch.zeros(int(d_delay)))

    def update(self, cost_return: float) -> float:
        """One dual step from the measured mean cost return per episode; the new λ."""
        error = float(cost_return) - self.cost_limit
        if self.rule == "dual_ascent":
            value = float(self.value) + self.lr * error
        else:
            alpha = self.ema_alpha
            self.integral.fill_(max(0.0, float(self.integral) + self.ki * error))
            self.smoothed_error.mul_(alpha).add_((1.0 - alpha) * error)
            costs = self.smoothed_costs
            smoothed_cost = alpha * float(costs[-1]) + (1.0 - alpha) * float(cost_return)
            rise = max(0.0, smoothed_cost - float(costs[0]))
            costs.copy_(torch.cat([costs[1:], costs.new_tensor([smoothed_cost])]))
            value = self.kp * float(self.smoothed_error) + float(self.integral) + self.kd * rise
        self.value.fill_(min(self.max_value, max(0.0, value)))
        return float(self.value)

    def extra_repr(self) -> str:
        return f"cost_limit={self.cost_limit}, rule={self.rule!r}, value={float(self.value):.4g}"
