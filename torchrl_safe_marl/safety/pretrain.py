"""Pretraining of the learned constraint model (Dalal et al. 2018, step 1).

Random actions are rolled out in the env and every agent's transition
``(o, a, c, c′)`` is stored; ``g(o; w_k)`` is then fitted by minimising
``‖c′_k − (c_k + g(o; w_k)ᵀa)‖²`` (eq. 3), one network per constraint, shared by
the agents. Any TorchRL env that writes ``(group, "observation")`` and
``(group, "constraint")`` works; when it also writes ``(group, "constraint_partner")``
the pair model ``c′ ≈ c + gᵀ(a − a_partner)`` is fitted instead (the partner's
random action otherwise shows up as unexplained noise).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

from torchrl_safe_marl.safety.constraint_model import LearnedConstraintModel
from torchrl_safe_marl.safety.projection import _one_thread

__all__ = ["FitReport", "collect_transitions", "fit_constraint_model"]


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
        baseline_mse: the error of predicting no change, ``mean Δc_k²``.
        analytic_r2_change: ``heldout_r2_change`` of the env's own jacobian
            (``(group, "constraint_jacobian")``) when it writes one: what a perfect
            first-order model reaches, the rest being curvature and contacts.
        jacobian_r2: when the env writes its jacobian ``J_k``, how closely
            ``g(o; w_k)`` matches it, ``1 − Σ‖g_k − J_k‖² / Σ‖J_k − mean J_k‖²`` over
            the held-out transitions.
        jacobian_r2_near: ``jacobian_r2`` over the held-out transitions whose
            constraint can bind within the step, ``c_k + ‖J_k‖₁ > 0`` (with actions in
            ``[-1, 1]``): the ones the safety layer acts on.
        train_loss: mean training loss of each epoch.
        num_train: training transitions (agent-steps).
        num_heldout: held-out transitions.
        coupled: whether the pair model with the partner's action was fitted.
    """

    heldout_mse: list[float]
    heldout_r2: list[float]
    heldout_r2_change: list[float]
    baseline_mse: list[float]
    analytic_r2_change: list[float] | None = None
    jacobian_r2: list[float] | None = None
    jacobian_r2_near: list[float] | None = None
    train_loss: list[float] = field(default_factory=list)
    num_train: int = 0
    num_heldout: int = 0
    coupled: bool = False

    def summary(self) -> str:
        """A small table, one row per constraint."""
        missing = [float("nan")] * len(self.heldout_mse)
        lines = [
            "constraint  heldout_mse  baseline_mse  r2_next  r2_change  analytic_r2_change"
            "  jacobian_r2  jacobian_r2_near"
        ]
        rows = zip(
            self.heldout_mse,
            self.baseline_mse,
            self.heldout_r2,
            self.heldout_r2_change,
            self.analytic_r2_change or missing,
            self.jacobian_r2 or missing,
            self.jacobian_r2_near or missing,
            strict=True,
        )
        for k, (mse, base, r2, r2_change, r2_analytic, jac, jac_near) in enumerate(rows):
            lines.append(
                f"{k:>10d}  {mse:11.3e}  {base:12.3e}  {r2:7.3f}  {r2_change:9.3f}  "
                f"{r2_analytic:18.3f}  {jac:11.3f}  {jac_near:16.3f}"
            )
        return "\n".join(lines)


def collect_transitions(
    env: EnvBase,
    num_episodes: int,
    *,
    group: str = "agents",
    steps_per_episode: int = 25,
    seed: int | None = None,
    observation_key: NestedKey | None = None,
    action_key: NestedKey | None = None,
    constraint_key: NestedKey | None = None,
    partner_key: NestedKey | None = None,
    jacobian_key: NestedKey | None = None,
) -> TensorDict:
    """Roll out uniformly random actions and flatten every agent-step (Dalal step 1).

    ``ceil(num_episodes / env.batch_size.numel())`` rollouts of ``steps_per_episode``
    steps are run with the env's ``rand_action`` (resets happen inside the rollouts);
    a transition is kept whatever its ``done`` flag, since ``("next", ...)`` holds the
    state reached by the step.

    Args:
        env: a TorchRL env writing the observation and the constraint values.
        num_episodes: number of episodes to sample (over all batched worlds).

    Keyword Args:
        group: the agents' group.
        steps_per_episode: rollout length.
        seed: seed of the env and of the random actions (the global torch RNG is left
            as it was).
        observation_key, action_key, constraint_key, partner_key, jacobian_key: the
            keys, by default ``(group, "observation")``, ``(group, "action")``,
            ``(group, "constraint")``, ``(group, "constraint_partner")`` and
            ``(group, "constraint_jacobian")``.

    Returns:
        a flat TensorDict ``[S]`` with ``observation`` ``[S, O]``, ``action``
        ``[S, A]``, ``constraint`` and ``next_constraint`` ``[S, K]``; when the env
        writes partners, also ``partner_action`` ``[S, K, A]`` (zero where none) and
        ``valid`` ``[S, K]``, false where the step changed the partner of constraint
        ``k`` (constraints sorted nearest first then compare different pairs); when it
        writes its jacobian, ``jacobian`` ``[S, K, A]``.
    """
    observation_key = observation_key or (group, "observation")
    action_key = action_key or (group, "action")
    constraint_key = constraint_key or (group, "constraint")
    partner_key = partner_key or (group, "constraint_partner")
    jacobian_key = jacobian_key or (group, "constraint_jacobian")
    num_rollouts = max(1, math.ceil(num_episodes / max(1, env.batch_size.numel())))
    rollouts = []
    with torch.random.fork_rng():
        if seed is not None:
            torch.manual_seed(seed)
            env.set_seed(seed)
        with torch.no_grad():
            for _ in range(num_rollouts):
                rollouts.append(env.rollout(steps_per_episode, break_when_any_done=False))
    data = torch.cat([r.reshape(-1) for r in rollouts])  # [R·B·T]
    observation = data.get(observation_key)  # [S', N, O]
    action = data.get(action_key)  # [S', N, A]
    constraint = data.get(constraint_key)  # [S', N, K]
    next_constraint = data.get(("next", *_as_tuple(constraint_key)))
    out = {
        "observation": observation.reshape(-1, observation.shape[-1]),
        "action": action.reshape(-1, action.shape[-1]),
        "constraint": constraint.reshape(-1, constraint.shape[-1]),
        "next_constraint": next_constraint.reshape(-1, constraint.shape[-1]),
    }
    jacobian = data.get(jacobian_key, None)
    if jacobian is not None:
        out["jacobian"] = jacobian.reshape(-1, *jacobian.shape[-2:])
    partner = data.get(partner_key, None)
    if partner is not None:
        # c′_k must be the same constraint's next value: the pair may change (nearest first)
        next_partner = data.get(("next", *_as_tuple(partner_key)))
        out["valid"] = (next_partner == partner).reshape(-1, constraint.shape[-1])
        n_actions = action.shape[-1]
        index = partner.clamp_min(0).flatten(-2).unsqueeze(-1).expand(-1, -1, n_actions)
        partner_action = action.gather(-2, index).view(*partner.shape, n_actions)
        partner_action = partner_action * (partner >= 0).unsqueeze(-1)
        out["partner_action"] = partner_action.reshape(-1, partner.shape[-1], n_actions)
    return TensorDict(out, batch_size=[out["action"].shape[0]])


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _train(
    model: LearnedConstraintModel,
    optimizer: torch.optim.Optimizer,
    tensors: dict[str, torch.Tensor],
    squared_errors: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, torch.Tensor]],
    epochs: int,
    batch_size: int,
    generator: torch.Generator,
) -> list[float]:
    """Minibatch Adam on the valid squared errors; the mean loss of each epoch."""
    num_train = next(iter(tensors.values())).shape[0]
    history = []
    for _ in range(epochs):
        permutation = torch.randperm(num_train, generator=generator)
        total, count = 0.0, 0.0
        for start in range(0, num_train, batch_size):
            index = permutation[start : start + batch_size]
            error, weight = squared_errors({key: value[index] for key, value in tensors.items()})
            loss = (error * weight).sum() / weight.sum().clamp_min(1.0)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * weight.sum().item()
            count += weight.sum().item()
        history.append(total / max(count, 1.0))
    return history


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


def _jacobian_r2(learned: torch.Tensor, exact: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``1 − Σ‖g_k − J_k‖² / Σ‖J_k − mean J_k‖²`` per constraint over weighted samples, ``[K]``."""
    mean = (exact * weight.unsqueeze(-1)).sum(0) / weight.sum(0).clamp_min(1.0).unsqueeze(-1)
    error = _masked_mean((learned - exact).square().sum(-1), weight)
    spread = _masked_mean((exact - mean).square().sum(-1), weight).clamp_min(1e-12)
    return 1.0 - error / spread


def fit_constraint_model(
    env: EnvBase | None,
    num_episodes: int = 200,
    hidden: int = 10,
    epochs: int = 30,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    *,
    group: str = "agents",
    activation: str = "relu",
    holdout: float = 0.2,
    steps_per_episode: int = 25,
    coupled: bool | None = None,
    data: TensorDictBase | None = None,
) -> tuple[LearnedConstraintModel, FitReport]:
    """Collect random-action data and fit ``g(o; w_k)`` (Dalal et al. step 1).

    Observations are standardised with the training set's mean and standard
    deviation (stored in the model); the model is trained with Adam on minibatches of
    the squared linearization error (eq. 3) and evaluated on a held-out share of the
    transitions.

    Args:
        env: any TorchRL env writing ``(group, "observation")`` and
            ``(group, "constraint")`` (e.g. :class:`~torchrl_safe_marl.envs.ParticleEnv`);
            ``None`` when ``data`` is given.
        num_episodes: random-action episodes to collect.
        hidden: hidden units per constraint network (10 as in Dalal et al.).
        epochs: passes over the training transitions.
        batch_size: minibatch size.
        lr: Adam's learning rate.
        seed: seed of the data collection, the split and the initialisation.

    Keyword Args:
        group: the agents' group.
        activation: hidden activation of the networks.
        holdout: share of the transitions kept for evaluation.
        steps_per_episode: rollout length.
        coupled: fit the pair model ``c′ ≈ c + gᵀ(a − a_partner)``; by default when the
            env writes ``(group, "constraint_partner")``.
        data: transitions from :func:`collect_transitions` to fit on instead of
            collecting new ones.

    Returns:
        the fitted :class:`LearnedConstraintModel` (reading ``(group, "observation")``)
        and its :class:`FitReport`.

    Examples:
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> env = ParticleEnv("navigation", num_envs=16, n_agents=3, seed=0)
        >>> model, report = fit_constraint_model(env, num_episodes=32, epochs=2)
        >>> len(report.heldout_r2) == env.observation_spec["agents", "constraint"].shape[-1]
        True
    """
    if not 0.0 < holdout < 1.0:
        raise ValueError(f"holdout must lie in (0, 1), got {holdout}")
    if data is None:
        if env is None:
            raise ValueError("fit_constraint_model needs an env or collected data")
        data = collect_transitions(
            env, num_episodes, group=group, steps_per_episode=steps_per_episode, seed=seed
        )
    if coupled is None:
        coupled = "partner_action" in data
    if coupled and "partner_action" not in data:
        raise ValueError("coupled=True needs the partner's action: the env writes no partners")
    generator = torch.Generator().manual_seed(seed)
    order = torch.randperm(data.shape[0], generator=generator)
    num_heldout = max(1, int(round(holdout * data.shape[0])))
    heldout, train = data[order[:num_heldout]], data[order[num_heldout:]]
    if train.shape[0] == 0:
        raise ValueError(f"not enough transitions ({data.shape[0]}) to hold {holdout:.0%} out")

    obs_dim = data["observation"].shape[-1]
    n_actions = data["action"].shape[-1]
    n_constraints = data["constraint"].shape[-1]
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = LearnedConstraintModel(
            obs_dim, n_actions, n_constraints, hidden=hidden, activation=activation, group=group
        )
    observation = train["observation"].float()
    model.set_normalization(observation.mean(0), observation.std(0))
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)

    def squared_errors(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Squared linearization errors ``[s, K]`` and their weights (0: invalid)."""
        error = model.loss(
            batch["observation"],
            batch["action"],
            batch["constraint"],
            batch["next_constraint"],
            reduction="none",
            partner_action=batch["partner_action"] if coupled else None,
        )
        return error, _weights(batch, error)

    tensors = {key: value.float() for key, value in train.items()}  # plain tensors: fast
    with _one_thread():  # tiny batches: intra-op threads only add synchronisation
        history = _train(model, optimizer, tensors, squared_errors, epochs, batch_size, generator)
    heldout = {key: value.float() for key, value in heldout.items()}
    with torch.no_grad():
        error, weight = squared_errors(heldout)
        constraint = heldout["constraint"].float()
        next_constraint = heldout["next_constraint"].float()
        mse = _masked_mean(error, weight)
        r2_next = 1.0 - mse / _masked_variance(next_constraint, weight)
        change = next_constraint - constraint
        r2_change = 1.0 - mse / _masked_variance(change, weight)
        analytic = jacobian_r2 = jacobian_r2_near = None
        if "jacobian" in heldout:
            jacobian = heldout["jacobian"].float()
            relative = heldout["action"].float().unsqueeze(-2)
            if coupled:
                relative = relative - heldout["partner_action"].float()
            prediction = constraint + (jacobian * relative).sum(-1)
            analytic_mse = _masked_mean((next_constraint - prediction).square(), weight)
            analytic = (1.0 - analytic_mse / _masked_variance(change, weight)).tolist()
            learned = model.jacobian(heldout["observation"])
            near = weight * (constraint + jacobian.abs().sum(-1) > 0).to(weight.dtype)
            jacobian_r2, jacobian_r2_near = (
                _jacobian_r2(learned, jacobian, w).tolist() for w in (weight, near)
            )
    report = FitReport(
        heldout_mse=mse.tolist(),
        heldout_r2=r2_next.tolist(),
        heldout_r2_change=r2_change.tolist(),
        baseline_mse=_masked_mean(change.square(), weight).tolist(),
        analytic_r2_change=analytic,
        jacobian_r2=jacobian_r2,
        jacobian_r2_near=jacobian_r2_near,
        train_loss=history,
        num_train=train.shape[0],
        num_heldout=num_heldout,
        coupled=bool(coupled),
    )
    return model, report
