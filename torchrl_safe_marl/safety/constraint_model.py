"""Models of the constraints' sensitivity to the action, ``g_k = ∂c_k(s')/∂a``.

Dalal et al. (2018, arXiv 1801.08757) linearize each constraint around the current
state (eq. 2):

    c_k(s') ≈ c_k(s) + g(o; w_k)ᵀ a,

with ``g(o; w_k)`` a small network of the observation, one per constraint, fitted on
random-action transitions by minimising ``‖c′_k − (c_k + g(o; w_k)ᵀa)‖²`` (eq. 3).
:class:`LearnedConstraintModel` is that model; :class:`AnalyticConstraintModel`
passes on a sensitivity the environment computes itself (our particle world writes
``(group, "constraint_jacobian")``). Both are TensorDict modules that write
``(group, "constraint_grad")`` ``[*, N, K, A]``, which is what
:class:`~torchrl_safe_marl.safety.layer.SafetyLayer` reads.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_safe_marl.envs.actuators import Actuator

__all__ = ["AnalyticConstraintModel", "ConstraintModelConfig", "LearnedConstraintModel"]

_ACTIVATIONS = {"relu": torch.relu, "tanh": torch.tanh, "elu": nn.functional.elu}


def _group_key(group: str, key: NestedKey | None, default: str) -> NestedKey:
    return (group, default) if key is None else key


@dataclass
class ConstraintModelConfig:
    """What rebuilds a :class:`LearnedConstraintModel`.

    Args:
        observation_dim: size ``O`` of an agent's observation.
        action_dim: size ``A`` of an agent's action.
        num_constraints: number ``K`` of constraints of an agent.
        hidden: hidden units of each constraint's network (Dalal et al.: 10).
        activation: ``"relu"`` (Dalal et al.), ``"tanh"`` or ``"elu"``.
    """

    observation_dim: int
    action_dim: int
    num_constraints: int
    hidden: int = 10
    activation: str = "relu"

    def __post_init__(self) -> None:
        for name in ("observation_dim", "action_dim", "num_constraints", "hidden"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(
                f"unknown activation {self.activation!r}; known: {sorted(_ACTIVATIONS)}"
            )


class LearnedConstraintModel(TensorDictModuleBase):
    """``g(o; w_k)``: one one-hidden-layer network per constraint (Dalal et al. eq. 2).

    The ``K`` networks ``o ↦ W2_k σ(W1_k o + b1_k) + b2_k ∈ R^A`` are evaluated together
    as batched matrix products, so the model costs one small MLP. Observations are
    standardised with a stored location and scale (:meth:`set_normalization`, part of
    the ``state_dict``).

    Args:
        observation_dim: ``O``.
        action_dim: ``A``.
        num_constraints: ``K``.

    Keyword Args:
        hidden: hidden units per constraint (10 as in Dalal et al.).
        activation: hidden activation, ``"relu"``, ``"tanh"`` or ``"elu"``.
        group: the agents' group in the tensordict (``"agents"``; TorchRL's
            ``PettingZooWrapper`` names MPE's group ``"agent"``).
        observation_key: key read, ``(group, "observation")`` by default.
        out_key: key written, ``(group, "constraint_grad")`` by default.

    Examples:
        >>> from tensordict import TensorDict
        >>> model = LearnedConstraintModel(6, 2, 3)
        >>> td = TensorDict({("agents", "observation"): torch.randn(4, 5, 6)}, [4])
        >>> model(td)["agents", "constraint_grad"].shape
        torch.Size([4, 5, 3, 2])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        num_constraints: int,
        *,
        hidden: int = 10,
        activation: str = "relu",
        group: str = "agents",
        observation_key: NestedKey | None = None,
        out_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        self.config = ConstraintModelConfig(
            observation_dim, action_dim, num_constraints, hidden, activation
        )
        self.observation_key = _group_key(group, observation_key, "observation")
        self.out_key = _group_key(group, out_key, "constraint_grad")
        self.in_keys = [self.observation_key]
        self.out_keys = [self.out_key]
        k, o, h, a = num_constraints, observation_dim, hidden, action_dim
        self.weight_in = nn.Parameter(torch.empty(k, o, h))  # [K, O, H]
        self.bias_in = nn.Parameter(torch.empty(k, h))
        self.weight_out = nn.Parameter(torch.empty(k, h, a))  # [K, H, A]
        self.bias_out = nn.Parameter(torch.empty(k, a))
        self.register_buffer("obs_loc", torch.zeros(o))
        self.register_buffer("obs_scale", torch.ones(o))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """``nn.Linear``'s initialisation, ``U(−1/√fan_in, 1/√fan_in)``, per constraint."""
        for weight, bias in ((self.weight_in, self.bias_in), (self.weight_out, self.bias_out)):
            bound = 1.0 / math.sqrt(weight.shape[1])
            nn.init.uniform_(weight, -bound, bound)
            nn.init.uniform_(bias, -bound, bound)

    @torch.no_grad()
    def set_normalization(self, loc: Tensor, scale: Tensor) -> None:
        """Standardise observations as ``(o − loc)/scale`` (zero scales count as one).

        Args:
            loc: ``[O]``.
            scale: ``[O]``.
        """
        self.obs_loc.copy_(loc.reshape(-1).to(self.obs_loc))
        scale = scale.reshape(-1).to(self.obs_scale)
        self.obs_scale.copy_(torch.where(scale > 1e-8, scale, torch.ones_like(scale)))

    def jacobian(self, observation: Tensor) -> Tensor:
        """``g(o; w_k)`` for every constraint.

        Args:
            observation: ``[*, O]``.

        Returns:
            ``[*, K, A]``.
        """
        if observation.shape[-1] != self.config.observation_dim:
            raise ValueError(
                f"observation has shape {tuple(observation.shape)}, expected [*, O] with "
                f"O = {self.config.observation_dim}"
            )
        lead, cfg = observation.shape[:-1], self.config
        x = ((observation - self.obs_loc) / self.obs_scale).reshape(1, -1, cfg.observation_dim)
        x = x.expand(cfg.num_constraints, -1, -1)  # [K, P, O]
        hidden = torch.baddbmm(self.bias_in.unsqueeze(1), x, self.weight_in)  # [K, P, H]
        hidden = _ACTIVATIONS[cfg.activation](hidden)
        grad = torch.baddbmm(self.bias_out.unsqueeze(1), hidden, self.weight_out)  # [K, P, A]
        return grad.transpose(0, 1).reshape(*lead, cfg.num_constraints, cfg.action_dim)

    def predict(
        self,
        observation: Tensor,
        constraint: Tensor,
        action: Tensor,
        partner_action: Tensor | None = None,
    ) -> Tensor:
        """The linearized next constraint values ``c_k + g(o; w_k)ᵀa`` (eq. 2).

        With ``partner_action`` (the action of the agent each constraint couples to,
        zero where there is none) the pair model ``c_k + g(o; w_k)ᵀ(a − a_partner)`` is
        used instead: a pair distance's sensitivity to the partner's action is the
        negated one, the convention of
        :func:`~torchrl_safe_marl.safety.projection.joint_projection`.

        Args:
            observation: ``[*, O]``.
            constraint: ``[*, K]``.
            action: ``[*, A]``.
            partner_action: ``[*, K, A]`` or ``None``.

        Returns:
            ``[*, K]``.
        """
        relative = action.unsqueeze(-2)
        if partner_action is not None:
            relative = relative - partner_action
        return constraint + (self.jacobian(observation) * relative).sum(-1)

    def loss(
        self,
        observation: Tensor,
        action: Tensor,
        constraint: Tensor,
        next_constraint: Tensor,
        reduction: str = "mean",
        partner_action: Tensor | None = None,
    ) -> Tensor:
        """``‖c′_k − (c_k + g(o; w_k)ᵀa)‖²`` (Dalal et al. eq. 3).

        Args:
            observation: ``[*, O]``.
            action: ``[*, A]``.
            constraint: ``c``, ``[*, K]``.
            next_constraint: ``c′``, ``[*, K]``.
            reduction: ``"mean"`` (over samples and constraints), ``"sum"``, or
                ``"none"`` (the squared errors ``[*, K]``).
            partner_action: ``[*, K, A]``, see :meth:`predict`.

        Returns:
            the loss.
        """
        prediction = self.predict(observation, constraint, action, partner_action)
        error = (next_constraint - prediction).square()
        if reduction == "none":
            return error
        if reduction == "sum":
            return error.sum()
        if reduction == "mean":
            return error.mean()
        raise ValueError(f"unknown reduction {reduction!r}; known: 'mean', 'sum', 'none'")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_key, self.jacobian(tensordict.get(self.observation_key)))
        return tensordict

    def save(self, path: str | Path) -> None:
        """Save the weights and the configuration that rebuilds the model."""
        torch.save(
            {
                "config": asdict(self.config),
                "keys": {"observation_key": self.observation_key, "out_key": self.out_key},
                "state_dict": self.state_dict(),
            },
            path,
        )

    @classmethod
    def load(cls, path: str | Path, **key_overrides: NestedKey) -> LearnedConstraintModel:
        """Rebuild a model saved with :meth:`save`.

        Args:
            path: the file.
            **key_overrides: ``group=``, ``observation_key=`` or ``out_key=`` to read and
                write other keys than the saved ones.
        """
        payload = torch.load(path, map_location="cpu", weights_only=False)
        config = payload["config"]
        keys = dict(payload["keys"])
        if "group" in key_overrides:
            keys = {}
        keys.update(key_overrides)
        model = cls(
            config["observation_dim"],
            config["action_dim"],
            config["num_constraints"],
            hidden=config["hidden"],
            activation=config["activation"],
            **keys,
        )
        model.load_state_dict(payload["state_dict"])
        return model


class AnalyticConstraintModel(TensorDictModuleBase):
    """The environment's own first-order model of its constraints.

    Where the force is linear in the action, the env writes ``∂c_k(s')/∂a_i`` itself
    as ``(group, "constraint_jacobian")`` ``[*, N, K, A]`` and this model passes it on
    as ``(group, "constraint_grad")``, the key the safety layer reads.

    With an ``actuator`` (a force not linear in the action, such as the UAV's
    thrust pointed by pitch and yaw), the env writes the sensitivity to the force,
    ``J = ∂c_k(s')/∂F`` ``(group, "constraint_force_jacobian")`` ``[*, N, K, D]``, and
    the model linearizes at the action it reads, ``ā`` (the proposal ``ã``, or the
    layer's last iterate when it re-linearizes)::

        c_k(s') ≈ ĉ_k + g_kᵀ(a_i − ā_i),   g_k = J_k·∂F/∂a(ā_i),
        ĉ_k = c_k + J_k·(F(ā_i) − F(ā_j))   (j the constraint's partner, if any)

    with the partner held at its own ``ā_j``. It writes ``g`` under ``out_key``,
    ``ĉ`` under ``(group, "constraint_prediction")`` and the partner's sensitivity
    ``−J_k·∂F/∂a(ā_j)`` under ``(group, "constraint_partner_grad")`` (read by the
    joint projection).

    Keyword Args:
        group: the agents' group.
        actuator: the force map, ``None`` for an env that writes ``∂c/∂a``.
        jacobian_key: key read without an actuator, ``(group, "constraint_jacobian")``.
        out_key: key written, ``(group, "constraint_grad")`` by default.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "constraint_jacobian"): torch.ones(2, 3, 4, 2)}, [2])
        >>> AnalyticConstraintModel()(td)["agents", "constraint_grad"].shape
        torch.Size([2, 3, 4, 2])
        >>> from torchrl_safe_marl.envs.actuators import ThrustActuator
        >>> model = AnalyticConstraintModel(actuator=ThrustActuator(accel=2.0))
        >>> td = TensorDict({
        ...     ("agents", "constraint_force_jacobian"): torch.ones(2, 3, 4, 3),
        ...     ("agents", "constraint"): torch.zeros(2, 3, 4),
        ...     ("agents", "constraint_partner"): torch.full((2, 3, 4), -1),
        ...     ("agents", "action"): torch.zeros(2, 3, 2),
        ... }, [2])
        >>> model(td)["agents", "constraint_prediction"][0, 0]
        tensor([2., 2., 2., 2.])
    """

    def __init__(
        self,
        *,
        group: str = "agents",
        actuator: Actuator | None = None,
        jacobian_key: NestedKey | None = None,
        out_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        self.actuator = actuator
        self.out_key = _group_key(group, out_key, "constraint_grad")
        if actuator is None:
            self.jacobian_key = _group_key(group, jacobian_key, "constraint_jacobian")
            self.in_keys = [self.jacobian_key]
            self.out_keys = [self.out_key]
            return
        self.jacobian_key = _group_key(group, jacobian_key, "constraint_force_jacobian")
        self.constraint_key = (group, "constraint")
        self.partner_key = (group, "constraint_partner")
        self.action_key = (group, "action")
        self.prediction_key = (group, "constraint_prediction")
        self.partner_grad_key = (group, "constraint_partner_grad")
        self.in_keys = [self.jacobian_key, self.constraint_key, self.partner_key, self.action_key]
        self.out_keys = [self.out_key, self.prediction_key, self.partner_grad_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        jacobian = tensordict.get(self.jacobian_key, None)
        if jacobian is None:
            raise KeyError(
                f"{self.jacobian_key} not found: the analytic constraint model needs an env "
                "that writes its constraint jacobian (use LearnedConstraintModel otherwise)"
            )
        if self.actuator is None:
            tensordict.set(self.out_key, jacobian)
            return tensordict
        action = tensordict.get(self.action_key)  # ā, [*, N, A]
        partner = tensordict.get(self.partner_key)  # [*, N, K]
        force = self.actuator.force(action)  # [*, N, D]
        force_grad = self.actuator.jacobian(action)  # [*, N, D, A]
        has_partner = (partner >= 0).unsqueeze(-1)  # [*, N, K, 1]
        index = partner.clamp_min(0)
        partner_force = _gather_agents(force, index) * has_partner  # [*, N, K, D]
        partner_force_grad = _gather_agents(force_grad, index)  # [*, N, K, D, A]
        relative_force = force.unsqueeze(-2) - partner_force
        prediction = tensordict.get(self.constraint_key) + (jacobian * relative_force).sum(-1)
        grad = (jacobian.unsqueeze(-1) * force_grad.unsqueeze(-3)).sum(-2)  # [*, N, K, A]
        partner_grad = -(jacobian.unsqueeze(-1) * partner_force_grad).sum(-2) * has_partner
        tensordict.set(self.out_key, grad)
        tensordict.set(self.prediction_key, prediction)
        tensordict.set(self.partner_grad_key, partner_grad)
        return tensordict


def _gather_agents(values: Tensor, index: Tensor) -> Tensor:
    """``values[..., index[..., i, k], :]`` for per-agent values ``[*, N, *F]``.

    Args:
        values: ``[*, N, *F]``.
        index: agent indices ``[*, N, K]``.

    Returns:
        ``[*, N, K, *F]``.
    """
    lead = index.shape[:-2]
    n_agents, n_slots = index.shape[-2:]
    feature = values.shape[len(lead) + 1 :]
    flat = index.reshape(*lead, n_agents * n_slots)
    flat = flat.reshape(*flat.shape, *(1,) * len(feature)).expand(*flat.shape, *feature)
    return torch.gather(values, len(lead), flat).reshape(*lead, n_agents, n_slots, *feature)
