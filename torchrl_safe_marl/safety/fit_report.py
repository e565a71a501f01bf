"""How well a learned constraint model predicts transitions: :class:`FitReport`.

:func:`evaluate_constraint_model` scores a fitted ``g(o; w_k)`` on transitions of
:func:`~torchrl_safe_marl.safety.transitions.collect_transitions` (held out, or of
another behaviour): the R² of the next constraint values and of their change, over all
transitions and over those whose constraint the step can violate, and, where the env
writes its own first-order model, that model's scores and how closely the learned action
gradient matches its jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from torchrl_safe_marl.envs.actuators import Actuator
from torchrl_safe_marl.safety.constraint_model import LearnedConstraintModel

__all__ = ["FitReport", "evaluate_constraint_model"]

# an R² over fewer transitions than this is reported as NaN (its variance is noise)
_MIN_SAMPLES = 10


@dataclass
class FitReport:
    """How well ``g(o; w_k)`` predicts the next constraint values, on held-out data.

    Attributes:
        heldout_mse: ``mean (c′_k − ĉ′_k)²`` per constraint.
        heldout_r2: ``1 − Σ(c′_k − ĉ′_k)² / Σ(c′_k − mean c′_k)²`` per constraint, the
            coefficient of determination of the regression target ``c′``.
        heldout_r2_change: the same for the change ``Δc_k = c′_k − c_k`` (the share of
            its variance the linearized term ``gᵀa`` explains), a stricter measure:
            ``c′ ≈ c`` alone already explains much of ``c′``.
        heldout_r2_change_near: ``heldout_r2_change`` over the held-out transitions
            whose constraint holds and can be violated by the step,
            ``c_k ≤ 0 < c_k + reach_k`` with ``reach_k`` the 99th percentile of
            ``|Δc_k|`` on the training transitions (the largest one-step change but
            for outliers): the ones the safety layer must keep safe (NaN where there
            are fewer than ten).
        num_heldout_near: the number of those transitions, per constraint.
        baseline_mse: the error of predicting no change, ``mean Δc_k²``.
        analytic_r2_change: ``heldout_r2_change`` of the env's own first-order model
            when it writes one (``(group, "constraint_jacobian")``, or
            ``(group, "constraint_force_jacobian")`` with the ``actuator`` given to
            the fit): what a perfect first-order model reaches, the rest being
            curvature and contacts.
        analytic_r2_change_near: the same over the transitions that can bind.
        jacobian_r2: when the env writes its jacobian ``J_k`` (or its force jacobian,
            with the actuator), how closely the model's action gradient at the
            transition's action matches it, ``1 − Σ‖∇f_k − J_k‖² / Σ‖J_k − mean J_k‖²``
            over the held-out transitions (``∇f_k = g(o; w_k)`` without action input).
        jacobian_r2_near: ``jacobian_r2`` over the held-out transitions whose
            constraint can bind within the step, ``c_k + ‖J_k‖₁ > 0`` (with actions in
            ``[-1, 1]``).
        train_loss: mean training loss of each epoch.
        num_train: training transitions (agent-steps).
        num_heldout: held-out transitions.
        coupled: whether the pair model with the partner's action was fitted.
        action_input: whether the networks read the action.
        partner_observation: whether they read each constraint's partner's observation.
    """

    heldout_mse: list[float]
    heldout_r2: list[float]
    heldout_r2_change: list[float]
    baseline_mse: list[float]
    heldout_r2_change_near: list[float] = field(default_factory=list)
    num_heldout_near: list[int] = field(default_factory=list)
    analytic_r2_change: list[float] | None = None
    analytic_r2_change_near: list[float] | None = None
    jacobian_r2: list[float] | None = None
    jacobian_r2_near: list[float] | None = None
    train_loss: list[float] = field(default_factory=list)
    num_train: int = 0
    num_heldout: int = 0
    coupled: bool = False
    action_input: bool = False
    partner_observation: bool = False

    def summary(self) -> str:
        """A small table, one row per constraint."""
        missing = [float("nan")] * len(self.heldout_mse)
        lines = [
            "constraint  heldout_mse  baseline_mse  r2_next  r2_change  r2_change_near  "
            "num_near  analytic_r2_change  analytic_r2_change_near  jacobian_r2  "
            "jacobian_r2_near"
        ]
        rows = zip(
            self.heldout_mse,
            self.baseline_mse,
            self.heldout_r2,
            self.heldout_r2_change,
            self.heldout_r2_change_near or missing,
            self.num_heldout_near or [0] * len(self.heldout_mse),
            self.analytic_r2_change or missing,
            self.analytic_r2_change_near or missing,
            self.jacobian_r2 or missing,
            self.jacobian_r2_near or missing,
            strict=True,
        )
        for k, row in enumerate(rows):
            mse, base, r2, r2_change, r2_near, n_near, analytic, analytic_near, jac, jac_near = row
            lines.append(
                f"{k:>10d}  {mse:11.3e}  {base:12.3e}  {r2:7.3f}  {r2_change:9.3f}  "
                f"{r2_near:14.3f}  {n_near:8d}  {analytic:18.3f}  {analytic_near:23.3f}  "
                f"{jac:11.3f}  {jac_near:16.3f}"
            )
        return "\n".join(lines)


def _weights(batch: dict[str, torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    """1 for the transitions whose constraint kept its identity, else 0, ``[s, K]``."""
    if "valid" in batch:
        return batch["valid"].to(like.dtype)
    return torch.ones_like(like)


def _masked_mean(value: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return (value * weight).sum(0) / weight.sum(0).clamp_min(1.0)


def _masked_variance(value: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    mean = _masked_mean(value, weight)
    return _masked_mean((value - mean).square(), weight).clamp_min(1e-12)


def _r2(squared_error: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> list[float]:
    """``1 − mean error² / var target`` per constraint over weighted samples (NaN: too few)."""
    mse = _masked_mean(squared_error, weight)
    r2 = 1.0 - mse / _masked_variance(target, weight)
    return torch.where(weight.sum(0) >= _MIN_SAMPLES, r2, torch.nan).tolist()


def _jacobian_r2(learned: torch.Tensor, exact: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``1 − Σ‖g_k − J_k‖² / Σ‖J_k − mean J_k‖²`` per constraint, weighted, ``[K]`` (NaN: too few)."""
    mean = (exact * weight.unsqueeze(-1)).sum(0) / weight.sum(0).clamp_min(1.0).unsqueeze(-1)
    error = _masked_mean((learned - exact).square().sum(-1), weight)
    spread = _masked_mean((exact - mean).square().sum(-1), weight).clamp_min(1e-12)
    return torch.where(weight.sum(0) >= _MIN_SAMPLES, 1.0 - error / spread, torch.nan)


def _reach(change: torch.Tensor, weight: torch.Tensor, quantile: float = 0.99) -> torch.Tensor:
    """The ``quantile`` of ``|Δc_k|`` over the weighted transitions, per constraint, ``[K]``."""
    reach = []
    for k in range(change.shape[-1]):
        values = change[:, k][weight[:, k] > 0].abs()
        reach.append(values.quantile(quantile) if values.numel() else values.new_zeros(()))
    return torch.stack(reach)


def _can_bind(constraint: torch.Tensor, reach: torch.Tensor) -> torch.Tensor:
    """Whether the step can violate each constraint, ``c_k ≤ 0 < c_k + reach_k``, ``[S, K]``."""
    return (constraint <= 0) & (constraint + reach > 0)


def _analytic(
    heldout: dict[str, torch.Tensor], coupled: bool, actuator: Actuator | None
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The env's first-order prediction of ``c′`` ``[S, K]`` and its action jacobian.

    From ``jacobian`` (``∂c/∂a``), or from ``force_jacobian`` (``∂c/∂F``) and the
    actuator's ``F(a)``, ``∂F/∂a``; ``None`` without either.
    """
    constraint, action = heldout["constraint"], heldout["action"]
    if "jacobian" in heldout:
        jacobian = heldout["jacobian"]  # [S, K, A]
        relative = action.unsqueeze(-2)
        if coupled:
            relative = relative - heldout["partner_action"]
        return constraint + (jacobian * relative).sum(-1), jacobian
    if "force_jacobian" not in heldout or actuator is None:
        return None
    force_jacobian = heldout["force_jacobian"]  # [S, K, D]
    force = actuator.force(action).unsqueeze(-2)  # [S, 1, D]
    if coupled:
        partner_force = actuator.force(heldout["partner_action"])  # [S, K, D]
        force = force - partner_force * heldout["has_partner"].unsqueeze(-1)
    jacobian = torch.einsum("skd,sda->ska", force_jacobian, actuator.jacobian(action))
    return constraint + (force_jacobian * force).sum(-1), jacobian


def evaluate_constraint_model(
    model: LearnedConstraintModel,
    data: TensorDictBase,
    *,
    actuator: Actuator | None = None,
    reach: torch.Tensor | None = None,
) -> FitReport:
    """How well a fitted model predicts the transitions ``data`` (a :class:`FitReport`).

    The pair model is evaluated when the model was fitted as one
    (``model.config.coupled``).

    Args:
        model: the model.
        data: transitions from :func:`collect_transitions` (e.g. of another behaviour
            than the fit's, or held out).

    Keyword Args:
        actuator: the env's force map, to compare with the env's first-order model
            where the env writes its force jacobian.
        reach: ``reach_k`` ``[K]`` of the "can be violated" subset (see
            :class:`FitReport`); by default from ``data`` itself.

    Returns:
        the report, without training fields (``num_heldout`` counts ``data``).

    Examples:
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> from torchrl_safe_marl.safety.pretrain import collect_transitions, fit_constraint_model
        >>> env = ParticleEnv("navigation", num_envs=16, n_agents=3, seed=0)
        >>> model, _ = fit_constraint_model(env, num_episodes=16, epochs=1)
        >>> report = evaluate_constraint_model(model, collect_transitions(env, 16, seed=1))
        >>> report.num_heldout
        1200
    """
    cfg = model.config
    coupled = cfg.coupled
    if coupled and "partner_action" not in data:
        raise ValueError("the model is a pair model: the data hold no partner actions")
    if cfg.partner_observation and "partner_observation" not in data:
        raise ValueError("the model reads partner observations: collect them with the data")
    heldout = {key: value.float() for key, value in data.items()}
    partner_observation = heldout["partner_observation"] if cfg.partner_observation else None
    constraint, next_constraint = heldout["constraint"], heldout["next_constraint"]
    change = next_constraint - constraint
    weight = _weights(heldout, change)
    if reach is None:
        reach = _reach(change, weight)
    with torch.no_grad():
        error = model.loss(
            heldout["observation"],
            heldout["action"],
            constraint,
            next_constraint,
            reduction="none",
            partner_action=heldout["partner_action"] if coupled else None,
            partner_observation=partner_observation,
        )
        near = weight * _can_bind(constraint, reach).to(weight.dtype)
        mse = _masked_mean(error, weight)
        r2_next = 1.0 - mse / _masked_variance(next_constraint, weight)
        analytic, analytic_near, jacobian_r2, jacobian_r2_near = _analytic_scores(
            model, heldout, actuator, weight, near, partner_observation
        )
    return FitReport(
        heldout_mse=mse.tolist(),
        heldout_r2=r2_next.tolist(),
        heldout_r2_change=_r2(error, change, weight),
        baseline_mse=_masked_mean(change.square(), weight).tolist(),
        heldout_r2_change_near=_r2(error, change, near),
        num_heldout_near=[int(n) for n in near.sum(0).tolist()],
        analytic_r2_change=analytic,
        analytic_r2_change_near=analytic_near,
        jacobian_r2=jacobian_r2,
        jacobian_r2_near=jacobian_r2_near,
        num_heldout=data.shape[0],
        coupled=bool(coupled),
        action_input=cfg.action_input,
        partner_observation=cfg.partner_observation,
    )


def _analytic_scores(
    model: LearnedConstraintModel,
    heldout: dict[str, torch.Tensor],
    actuator: Actuator | None,
    weight: torch.Tensor,
    near: torch.Tensor,
    partner_observation: torch.Tensor | None,
) -> tuple[list[float] | None, ...]:
    """:class:`FitReport`'s ``analytic_r2_change``, ``analytic_r2_change_near``,
    ``jacobian_r2`` and ``jacobian_r2_near`` (``None`` without the env's first-order
    model), over the transitions of weights ``weight`` and ``near`` ``[S, K]``."""
    reference = _analytic(heldout, model.config.coupled, actuator)
    if reference is None:
        return None, None, None, None
    constraint, next_constraint = heldout["constraint"], heldout["next_constraint"]
    change = next_constraint - constraint
    prediction, jacobian = reference
    analytic_error = (next_constraint - prediction).square()
    analytic = _r2(analytic_error, change, weight)
    analytic_near = _r2(analytic_error, change, near)
    _, learned = model.linearize(heldout["observation"], heldout["action"], partner_observation)
    binds = weight * (constraint + jacobian.abs().sum(-1) > 0).to(weight.dtype)
    jacobian_r2, jacobian_r2_near = (
        _jacobian_r2(learned, jacobian, w).tolist() for w in (weight, binds)
    )
    return analytic, analytic_near, jacobian_r2, jacobian_r2_near
