"""Pretraining of the learned constraint model (Dalal et al. 2018, step 1).

Random actions are rolled out in the env and every agent's transition
``(o, a, c, c′)`` is stored; ``g(o; w_k)`` is then fitted by minimising
``‖c′_k − (c_k + g(o; w_k)ᵀa)‖²`` (eq. 3), one network per constraint, shared by
the agents. Any TorchRL env that writes ``(group, "observation")`` and
``(group, "constraint")`` works; when it also writes ``(group, "constraint_partner")``
the pair model ``c′ ≈ c + gᵀ(a − a_partner)`` is fitted instead (the partner's
random action otherwise shows up as unexplained noise).

Random flights rarely bring agents close, and the transitions near a collision are
the ones the safety layer acts on. The data can instead come from a behaviour
policy (e.g. a scripted controller whose agents converge) whose actions are mixed
with random ones (``policy``, ``random_fraction``, ``action_noise``), and the fit
can weight the transitions whose constraint can bind within the step
(``near_weight``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

from torchrl_safe_marl.envs.actuators import Actuator
from torchrl_safe_marl.safety.constraint_model import LearnedConstraintModel
from torchrl_safe_marl.safety.qp.driver import _one_thread

__all__ = ["FitReport", "collect_transitions", "evaluate_constraint_model", "fit_constraint_model"]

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


class _MixedBehaviour(TensorDictModuleBase):
    """A policy's actions, noised and in part replaced by uniformly random ones.

    Each agent-step takes ``clip(π(o) + ε, low, high)``, ``ε ~ N(0, action_noise²)``,
    or with probability ``random_fraction`` a uniform action of the env's spec.
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        env: EnvBase,
        action_key: NestedKey,
        random_fraction: float,
        action_noise: float,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.spec = env.full_action_spec[action_key]
        self.action_key = action_key
        self.random_fraction = random_fraction
        self.action_noise = action_noise
        self.in_keys = list(policy.in_keys)
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        action = tensordict.get(self.action_key)  # [B, N, A]
        if self.action_noise > 0:
            action = action + self.action_noise * torch.randn_like(action)
        low, high = self.spec.space.low.to(action), self.spec.space.high.to(action)
        action = torch.maximum(torch.minimum(action, high), low)
        if self.random_fraction > 0:
            random_action = self.spec.rand().to(action)  # [B, N, A]
            replace = torch.rand(action.shape[:-1], device=action.device) < self.random_fraction
            action = torch.where(replace.unsqueeze(-1), random_action, action)
        tensordict.set(self.action_key, action)
        return tensordict


def collect_transitions(
    env: EnvBase,
    num_episodes: int,
    *,
    group: str = "agents",
    steps_per_episode: int = 25,
    seed: int | None = None,
    policy: TensorDictModuleBase | None = None,
    random_fraction: float = 0.0,
    action_noise: float = 0.0,
    partner_observation: bool = False,
    observation_key: NestedKey | None = None,
    action_key: NestedKey | None = None,
    constraint_key: NestedKey | None = None,
    partner_key: NestedKey | None = None,
    jacobian_key: NestedKey | None = None,
    force_jacobian_key: NestedKey | None = None,
) -> TensorDict:
    """Roll out random (or behaviour) actions and flatten every agent-step (Dalal step 1).

    ``ceil(num_episodes / env.batch_size.numel())`` rollouts of ``steps_per_episode``
    steps are run with the env's ``rand_action``, or with ``policy`` (resets happen
    inside the rollouts); a transition is kept whatever its ``done`` flag, since
    ``("next", ...)`` holds the state reached by the step.

    Args:
        env: a TorchRL env writing the observation and the constraint values.
        num_episodes: number of episodes to sample (over all batched worlds).

    Keyword Args:
        group: the agents' group.
        steps_per_episode: rollout length.
        seed: seed of the env and of the random actions (the global torch RNG is left
            as it was).
        policy: a TensorDict module writing the action, the behaviour whose states
            are sampled instead of random actions' (e.g. a scripted controller,
            whose agents meet); ``None``: uniformly random actions.
        random_fraction: with ``policy``, the probability with which each agent-step
            takes a uniformly random action instead of the policy's, so that the
            data also shows the actions the policy does not take.
        action_noise: with ``policy``, the standard deviation of a Gaussian noise
            added to its actions (then clipped to the action box).
        partner_observation: also keep the observation of each constraint's partner
            (``K`` observations a transition: memory).
        observation_key, action_key, constraint_key, partner_key, jacobian_key,
        force_jacobian_key: the keys, by default ``(group, "observation")``,
            ``(group, "action")``, ``(group, "constraint")``,
            ``(group, "constraint_partner")``, ``(group, "constraint_jacobian")`` and
            ``(group, "constraint_force_jacobian")``.

    Returns:
        a flat TensorDict ``[S]`` with ``observation`` ``[S, O]``, ``action``
        ``[S, A]``, ``constraint`` and ``next_constraint`` ``[S, K]``; when the env
        writes partners, also ``partner_action`` ``[S, K, A]`` (zero where none),
        ``has_partner`` ``[S, K]`` and ``valid`` ``[S, K]``, false where the step
        changed the partner of constraint ``k`` (constraints sorted nearest first
        then compare different pairs), and if asked ``partner_observation``
        ``[S, K, O]`` (zero where none); when it writes its jacobian, ``jacobian``
        ``[S, K, A]``, and its force jacobian, ``force_jacobian`` ``[S, K, D]``.

    Examples:
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> from torchrl_safe_marl.envs.scripted import TargetSeekingUAVController
        >>> env = ParticleEnv("uav", num_envs=4, n_agents=3, seed=0)
        >>> data = collect_transitions(
        ...     env, 4, policy=TargetSeekingUAVController(), random_fraction=0.2, seed=0
        ... )
        >>> data["force_jacobian"].shape[1:]
        torch.Size([3, 3])
    """
    _check_behaviour(policy, random_fraction, action_noise)
    observation_key = observation_key or (group, "observation")
    action_key = action_key or (group, "action")
    constraint_key = constraint_key or (group, "constraint")
    partner_key = partner_key or (group, "constraint_partner")
    jacobian_key = jacobian_key or (group, "constraint_jacobian")
    force_jacobian_key = force_jacobian_key or (group, "constraint_force_jacobian")
    if policy is not None:
        policy = _MixedBehaviour(policy, env, action_key, random_fraction, action_noise)
    data = _rollout_steps(env, num_episodes, steps_per_episode, seed, policy)  # [R·B·T]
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
    for name, key in (("jacobian", jacobian_key), ("force_jacobian", force_jacobian_key)):
        jacobian = data.get(key, None)
        if jacobian is not None:
            out[name] = jacobian.reshape(-1, *jacobian.shape[-2:])
    partner = data.get(partner_key, None)
    if partner is not None:
        # c′_k must be the same constraint's next value: the pair may change (nearest first)
        next_partner = data.get(("next", *_as_tuple(partner_key)))
        out["valid"] = (next_partner == partner).reshape(-1, constraint.shape[-1])
        out.update(_partner_fields(partner, observation, action, partner_observation))
    elif partner_observation:
        raise ValueError("partner_observation needs an env that writes constraint partners")
    return TensorDict(out, batch_size=[out["action"].shape[0]])


def _check_behaviour(
    policy: TensorDictModuleBase | None, random_fraction: float, action_noise: float
) -> None:
    """The behaviour arguments of :func:`collect_transitions`: a ``ValueError`` if wrong."""
    if not 0.0 <= random_fraction <= 1.0:
        raise ValueError(f"random_fraction must lie in [0, 1], got {random_fraction}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be non-negative, got {action_noise}")
    if policy is None and (random_fraction > 0 or action_noise > 0):
        raise ValueError(
            "random_fraction and action_noise mix a behaviour policy's actions: give a policy "
            "(without one every action is random)"
        )


def _rollout_steps(
    env: EnvBase,
    num_episodes: int,
    steps_per_episode: int,
    seed: int | None,
    policy: TensorDictModuleBase | None,
) -> TensorDictBase:
    """Enough rollouts for ``num_episodes``, every step flat, ``[R·B·T]``; the global
    torch RNG is left as it was."""
    num_rollouts = max(1, math.ceil(num_episodes / max(1, env.batch_size.numel())))
    rollouts = []
    with torch.random.fork_rng():
        if seed is not None:
            torch.manual_seed(seed)
            env.set_seed(seed)
        with torch.no_grad():
            for _ in range(num_rollouts):
                rollout = env.rollout(steps_per_episode, policy, break_when_any_done=False)
                rollouts.append(rollout)
    return torch.cat([r.reshape(-1) for r in rollouts])


def _of_partners(values: torch.Tensor, partner: torch.Tensor) -> torch.Tensor:
    """Each constraint's partner's ``values`` ``[S', N, K, F]`` (zero where none), from
    the agents' ``values`` ``[S', N, F]`` and the partner indices ``[S', N, K]``."""
    size = values.shape[-1]
    index = partner.clamp_min(0).flatten(-2).unsqueeze(-1).expand(-1, -1, size)
    of_partners = values.gather(-2, index).view(*partner.shape, size)
    return of_partners * (partner >= 0).unsqueeze(-1)


def _partner_fields(
    partner: torch.Tensor,
    observation: torch.Tensor,
    action: torch.Tensor,
    partner_observation: bool,
) -> dict[str, torch.Tensor]:
    """The flat ``partner_action`` ``[S, K, A]``, ``has_partner`` ``[S, K]`` and, if asked,
    ``partner_observation`` ``[S, K, O]`` of :func:`collect_transitions`."""
    n_constraints = partner.shape[-1]
    fields = {
        "partner_action": _of_partners(action, partner).reshape(
            -1, n_constraints, action.shape[-1]
        ),
        "has_partner": (partner >= 0).reshape(-1, n_constraints),
    }
    if partner_observation:
        fields["partner_observation"] = _of_partners(observation, partner).reshape(
            -1, n_constraints, observation.shape[-1]
        )
    return fields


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
    action_input: bool = False,
    partner_observation: bool = False,
    policy: TensorDictModuleBase | None = None,
    random_fraction: float = 0.0,
    action_noise: float = 0.0,
    near_weight: float = 1.0,
    actuator: Actuator | None = None,
    data: TensorDictBase | None = None,
) -> tuple[LearnedConstraintModel, FitReport]:
    """Collect transitions (random actions by default) and fit ``g(o; w_k)`` (Dalal step 1).

    Observations are standardised with the training set's mean and standard
    deviation (stored in the model); the model is trained with Adam on minibatches of
    the squared linearization error (eq. 3) and evaluated on a held-out share of the
    transitions.

    Args:
        env: any TorchRL env writing ``(group, "observation")`` and
            ``(group, "constraint")`` (e.g. :class:`~torchrl_safe_marl.envs.ParticleEnv`);
            ``None`` when ``data`` is given.
        num_episodes: episodes to collect.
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
        coupled: fit the pair model ``c′ ≈ c + f(o, a) − f(o, a_partner)``
            (``c + gᵀ(a − a_partner)`` without action input); by default when the env
            writes ``(group, "constraint_partner")``.
        action_input: fit ``g(o, a; w_k)``, networks of the observation and the
            action (:class:`~torchrl_safe_marl.safety.constraint_model.LearnedConstraintModel`),
            for actions that act nonlinearly.
        partner_observation: each constraint's network also reads the observation of
            the agent the constraint couples to.
        policy, random_fraction, action_noise: the behaviour the data is collected
            with, see :func:`collect_transitions` (``None``: uniformly random actions).
        near_weight: weight in the loss of the transitions whose constraint the step
            can violate (``c_k ≤ 0 < c_k + reach_k``, see :class:`FitReport`),
            relative to the others' 1.
        actuator: the env's force map, when it writes its force jacobian
            ``(group, "constraint_force_jacobian")`` rather than ``∂c/∂a``: the
            report then compares the model with the env's first-order model.
        data: transitions from :func:`collect_transitions` to fit on instead of
            collecting new ones.

    Returns:
        the fitted :class:`LearnedConstraintModel` (reading ``(group, "observation")``,
        and with action input the action, the constraints and their partners) and its
        :class:`FitReport`.

    Examples:
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> env = ParticleEnv("navigation", num_envs=16, n_agents=3, seed=0)
        >>> model, report = fit_constraint_model(env, num_episodes=32, epochs=2)
        >>> len(report.heldout_r2) == env.observation_spec["agents", "constraint"].shape[-1]
        True
        >>> model, report = fit_constraint_model(env, num_episodes=32, epochs=2, action_input=True)
        >>> ("agents", "action") in model.in_keys
        True
    """
    if not 0.0 < holdout < 1.0:
        raise ValueError(f"holdout must lie in (0, 1), got {holdout}")
    if not near_weight > 0:
        raise ValueError(f"near_weight must be positive, got {near_weight}")
    if data is None:
        if env is None:
            raise ValueError("fit_constraint_model needs an env or collected data")
        data = collect_transitions(
            env,
            num_episodes,
            group=group,
            steps_per_episode=steps_per_episode,
            seed=seed,
            policy=policy,
            random_fraction=random_fraction,
            action_noise=action_noise,
            partner_observation=partner_observation,
        )
    coupled = _coupling(data, coupled, partner_observation)
    generator = torch.Generator().manual_seed(seed)
    heldout, train = _split(data, holdout, generator)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = LearnedConstraintModel(
            data["observation"].shape[-1],
            data["action"].shape[-1],
            data["constraint"].shape[-1],
            hidden=hidden,
            activation=activation,
            action_input=action_input,
            coupled=coupled,
            partner_observation=partner_observation,
            group=group,
        )
    squared_errors = _squared_errors(model, coupled, partner_observation, near_weight)
    history, reach = _fit(
        model, train, squared_errors, near_weight, lr, epochs, batch_size, generator
    )
    report = evaluate_constraint_model(model, heldout, actuator=actuator, reach=reach)
    report.train_loss = history
    report.num_train = train.shape[0]
    return model, report


def _fit(
    model: LearnedConstraintModel,
    train: TensorDictBase,
    squared_errors: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, torch.Tensor]],
    near_weight: float,
    lr: float,
    epochs: int,
    batch_size: int,
    generator: torch.Generator,
) -> tuple[list[float], torch.Tensor]:
    """Standardise ``model``'s observations on ``train`` and fit it there with Adam, the
    transitions that can bind weighted ``near_weight``; the mean loss of each epoch and
    ``reach_k`` ``[K]`` of the training transitions."""
    observation = train["observation"].float()
    model.set_normalization(observation.mean(0), observation.std(0))
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    tensors = {key: value.float() for key, value in train.items()}  # plain tensors: fast
    train_change = tensors["next_constraint"] - tensors["constraint"]
    reach = _reach(train_change, _weights(tensors, train_change))  # [K]
    if near_weight != 1.0:
        tensors["near"] = _can_bind(tensors["constraint"], reach).float()
    with _one_thread():  # tiny batches: intra-op threads only add synchronisation
        history = _train(model, optimizer, tensors, squared_errors, epochs, batch_size, generator)
    return history, reach


def _coupling(data: TensorDictBase, coupled: bool | None, partner_observation: bool) -> bool:
    """Whether to fit the pair model (by default where ``data`` hold partners'
    actions); a ``ValueError`` where ``data`` lack what the fit asks for."""
    if partner_observation and "partner_observation" not in data:
        raise ValueError(
            "partner_observation=True needs data collected with partner_observation=True"
        )
    if coupled is None:
        coupled = "partner_action" in data
    if coupled and "partner_action" not in data:
        raise ValueError("coupled=True needs the partner's action: the env writes no partners")
    return bool(coupled)


def _split(
    data: TensorDictBase, holdout: float, generator: torch.Generator
) -> tuple[TensorDictBase, TensorDictBase]:
    """A random ``holdout`` share of ``data`` (at least one transition) and the rest."""
    order = torch.randperm(data.shape[0], generator=generator)
    num_heldout = max(1, int(round(holdout * data.shape[0])))
    heldout, train = data[order[:num_heldout]], data[order[num_heldout:]]
    if train.shape[0] == 0:
        raise ValueError(f"not enough transitions ({data.shape[0]}) to hold {holdout:.0%} out")
    return heldout, train


def _squared_errors(
    model: LearnedConstraintModel, coupled: bool, partner_observation: bool, near_weight: float
) -> Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, torch.Tensor]]:
    """The loss terms of a minibatch for :func:`_train`."""

    def squared_errors(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Squared linearization errors ``[s, K]`` and their weights (0: invalid)."""
        error = model.loss(
            batch["observation"],
            batch["action"],
            batch["constraint"],
            batch["next_constraint"],
            reduction="none",
            partner_action=batch["partner_action"] if coupled else None,
            partner_observation=batch["partner_observation"] if partner_observation else None,
        )
        weight = _weights(batch, error)
        if "near" in batch:
            weight = weight * (1.0 + (near_weight - 1.0) * batch["near"])
        return error, weight

    return squared_errors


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
