"""Pretraining of the learned constraint model (Dalal et al. 2018, step 1): its fit.

Random actions are rolled out in the env and every agent's transition
``(o, a, c, c′)`` is stored (:mod:`~torchrl_safe_marl.safety.transitions`);
``g(o; w_k)`` is then fitted by minimising ``‖c′_k − (c_k + g(o; w_k)ᵀa)‖²`` (eq. 3),
one network per constraint, shared by the agents, and scored on a held-out share of
the transitions (:mod:`~torchrl_safe_marl.safety.fit_report`). Observations are
standardised with the training set's mean and standard deviation (stored in the model);
the model is trained with Adam on minibatches of the squared linearization error.

Any TorchRL env that writes ``(group, "observation")`` and ``(group, "constraint")``
works; when it also writes ``(group, "constraint_partner")`` the pair model
``c′ ≈ c + f(o, a) − f(o, a_partner)`` (``c + gᵀ(a − a_partner)`` without action input)
is fitted instead (the partner's random action otherwise shows up as unexplained noise).
With ``action_input`` the networks read the observation and the action, ``g(o, a; w_k)``
(:class:`~torchrl_safe_marl.safety.constraint_model.LearnedConstraintModel`), for actions
that act nonlinearly. The fit can weight the transitions whose constraint the step can
violate (``c_k ≤ 0 < c_k + reach_k``, see
:class:`~torchrl_safe_marl.safety.fit_report.FitReport`) by ``near_weight``, relative to
the others' 1. With ``hold = H > 1`` every action is held for ``H`` agent steps and the
model is fitted on the change over them, ``‖c_k(s_{t+H}) − (c_k(s_t) + g(o_t; w_k)ᵀa_t)‖²``
(:mod:`~torchrl_safe_marl.safety.transitions`): the effect of a command held, for an env
whose actuators answer late, where one step's change is mostly the earlier commands'.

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

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from torchrl_safe_marl.envs.actuators import Actuator
from torchrl_safe_marl.safety.constraint_model import LearnedConstraintModel
from torchrl_safe_marl.safety.fit_report import (
    FitReport,
    _can_bind,
    _reach,
    _weights,
    evaluate_constraint_model,
)
from torchrl_safe_marl.safety.qp.driver import _one_thread
from torchrl_safe_marl.safety.transitions import collect_transitions

__all__ = ["FitReport", "collect_transitions", "evaluate_constraint_model", "fit_constraint_model"]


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
    hold: int = 1,
) -> tuple[LearnedConstraintModel, FitReport]:
    """Collect transitions (random actions by default) and fit ``g(o; w_k)`` (Dalal step 1).

    Args:
        env: any TorchRL env writing ``(group, "observation")`` and ``(group, "constraint")``
            (e.g. :class:`~torchrl_safe_marl.envs.ParticleEnv`); ``None`` with ``data``.
        num_episodes: episodes to collect.
        hidden: hidden units per constraint network (10 as in Dalal et al.).
        epochs, batch_size, lr: Adam's passes over the training transitions, minibatch
            size and learning rate.
        seed: seed of the data collection, the split and the initialisation.

    Keyword Args:
        group, activation: the agents' group; the networks' hidden activation.
        holdout: share of the transitions kept for evaluation.
        coupled: fit the pair model; by default when the env writes partners.
        action_input: fit ``g(o, a; w_k)``, networks of the observation and the action.
        partner_observation: each constraint's network also reads its partner's observation.
        steps_per_episode, policy, random_fraction, action_noise: how the data are collected,
            see :func:`collect_transitions` (``policy=None``: uniformly random actions).
        near_weight: loss weight of the transitions the step can violate (module docstring).
        actuator: the env's force map, when it writes ``(group, "constraint_force_jacobian")``
            rather than ``∂c/∂a``: the report then compares with the env's first-order model.
        data: transitions from :func:`collect_transitions` to fit on instead of new ones.
        hold: ``H``: each action is held for ``H`` agent steps and the model fitted on
            ``c_k(s_{t+H}) ≈ c_k(s_t) + g(o_t; w_k)ᵀa_t``, see :func:`collect_transitions`
            (1, the default: Dalal et al.'s one-step transitions). How the transitions are
            collected: with ``data`` (collected with their own ``hold``) it must stay 1.

    Returns:
        the fitted :class:`LearnedConstraintModel` (reading ``(group, "observation")``, and
        with action input the action, the constraints and their partners), its :class:`FitReport`.
    """
    _check_fit_options(env, data, holdout, near_weight)
    if data is not None and hold != 1:
        raise ValueError(
            f"hold={hold!r} sets how transitions are collected: with data, collect them "
            "with collect_transitions(..., hold=...) and leave hold at 1"
        )
    if data is None:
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
            hold=hold,
        )
    coupled = _coupling(data, coupled, partner_observation)
    generator = torch.Generator().manual_seed(seed)
    heldout, train = _split(data, holdout, generator)
    model = _initial_model(
        data, seed, hidden, activation, action_input, coupled, partner_observation, group
    )
    squared_errors = _squared_errors(model, coupled, partner_observation, near_weight)
    history, reach = _fit(
        model, train, squared_errors, near_weight, lr, epochs, batch_size, generator
    )
    report = evaluate_constraint_model(model, heldout, actuator=actuator, reach=reach)
    report.train_loss = history
    report.num_train = train.shape[0]
    return model, report


def _check_fit_options(
    env: EnvBase | None, data: TensorDictBase | None, holdout: float, near_weight: float
) -> None:
    """A ``ValueError`` for a ``holdout`` outside ``(0, 1)``, a non-positive
    ``near_weight``, or neither an env nor data."""
    if not 0.0 < holdout < 1.0:
        raise ValueError(f"holdout must lie in (0, 1), got {holdout}")
    if not near_weight > 0:
        raise ValueError(f"near_weight must be positive, got {near_weight}")
    if data is None and env is None:
        raise ValueError("fit_constraint_model needs an env or collected data")


def _initial_model(
    data: TensorDictBase,
    seed: int,
    hidden: int,
    activation: str,
    action_input: bool,
    coupled: bool,
    partner_observation: bool,
    group: str,
) -> LearnedConstraintModel:
    """The model to fit on ``data``, initialised from ``seed`` (the global torch RNG is
    left as it was)."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return LearnedConstraintModel(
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
