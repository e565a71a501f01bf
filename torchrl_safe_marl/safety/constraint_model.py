"""The constraint model: each constraint's jacobian in the action, ``g_k = ∂c_k(s')/∂a``.

Dalal et al. (2018, arXiv 1801.08757) linearize each constraint around the current
state (eq. 2):

    c_k(s') ≈ c_k(s) + g(o; w_k)ᵀ a,

with ``g(o; w_k)`` a small network of the observation, one per constraint, fitted on
random-action transitions by minimising ``‖c′_k − (c_k + g(o; w_k)ᵀa)‖²`` (eq. 3).
:class:`LearnedConstraintModel` is that model, with two extensions: ``g(o, a; w_k)``
for actions that act nonlinearly, linearized at the action it reads, and networks
that also read the observation of each constraint's partner.
:class:`AnalyticConstraintModel` uses the jacobian the environment computes itself
(our particle world writes ``(group, "constraint_jacobian")``). Both are TensorDict
modules that leave ``(group, "constraint_jacobian")`` ``[*, N, K, A]`` in the
tensordict, which is what :class:`~torchrl_safe_marl.safety.layer.SafetyLayer` reads.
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

from torchrl_safe_marl.data_files import CheckpointError, read_data, save_data
from torchrl_safe_marl.envs.actuators import Actuator

__all__ = ["AnalyticConstraintModel", "ConstraintModelConfig", "LearnedConstraintModel"]

_ACTIVATIONS = {"relu": torch.relu, "tanh": torch.tanh, "elu": nn.functional.elu}
# σ′(z) of each activation, for the action gradient of the action-input model
_DERIVATIVES = {
    "relu": lambda z: (z > 0).to(z.dtype),
    "tanh": lambda z: 1.0 - torch.tanh(z).square(),
    "elu": lambda z: torch.where(z > 0, torch.ones_like(z), torch.exp(z.clamp_max(0.0))),
}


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
        action_input: the networks read the action too, ``g(o, a; w_k)``.
        coupled: the model was fitted as the pair model, with each constraint's
            partner's action; with ``action_input`` the model then also holds each
            partner at its own action when it linearizes.
        partner_observation: each constraint's network also reads the observation
            of the agent the constraint couples to (zeros where there is none).
    """

    observation_dim: int
    action_dim: int
    num_constraints: int
    hidden: int = 10
    activation: str = "relu"
    action_input: bool = False
    coupled: bool = False
    partner_observation: bool = False

    def __post_init__(self) -> None:
        for name in ("observation_dim", "action_dim", "num_constraints", "hidden"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(
                f"unknown activation {self.activation!r}; known: {sorted(_ACTIVATIONS)}"
            )

    @property
    def input_dim(self) -> int:
        """Inputs ``I`` of each network: ``O``, ``+ O`` with the partner's, ``+ A``."""
        partner = self.observation_dim if self.partner_observation else 0
        return self.observation_dim + partner + (self.action_dim if self.action_input else 0)


class LearnedConstraintModel(TensorDictModuleBase):
    """``g(o; w_k)``: one one-hidden-layer network per constraint (Dalal et al. eq. 2).

    The ``K`` networks ``x_k ↦ W2_k σ(W1_k x_k + b1_k) + b2_k ∈ R^A`` are evaluated
    together as batched matrix products, so the model costs one small MLP.
    Observations are standardised with a stored location and scale
    (:meth:`set_normalization`, part of the ``state_dict``).

    By default ``x_k = o`` and the model is Dalal et al.'s: it writes ``g(o; w_k)`` and
    the layer projects onto ``c_k + g_kᵀa ≤ C_k``. Two extensions, for constraints
    whose jacobian the observation shows only indirectly:

    * ``partner_observation``: constraint ``k``'s network also reads the observation
      ``o_j`` of the agent ``j`` it couples to (``(group, "constraint_partner")``,
      zeros for obstacles and walls), ``x_k = (o_i, o_j)``: a pair constraint is
      about the pair's relative state, which is then a linear function of the input,
      rather than a choice among the others listed in ``o_i``.
    * ``action_input``: the networks also read the action, ``x_k = (…, a)``, and the
      model predicts the change of each constraint as ``f_k(o, a) = g(o, a; w_k)ᵀa``
      (eq. 3's form, now nonlinear in ``a``). It reads the action ``ā`` in the
      tensordict (the proposal ``ã``, or the layer's last iterate when it
      re-linearizes, ``SafetyLayer(iterations=…)``) and writes the first-order model
      of the prediction at ``ā``::

          c_k(s') ≈ ĉ_k + ∇f_k(o, ā_i)ᵀ(a_i − ā_i),
          ĉ_k = c_k + f_k(o, ā_i) − f_k(o, ā_j)   (the last term with ``coupled`` only)

      with ``j`` the constraint's partner held at its own ``ā_j``, as
      :class:`AnalyticConstraintModel` does. ``∇f_k`` goes under ``out_key``, ``ĉ``
      under ``(group, "constraint_prediction")`` and, with ``coupled``, the partner's
      jacobian ``−∇f_k(o, ā_j)`` under ``(group, "constraint_partner_jacobian")``. The
      gradient is exact (the networks' chain rule): ``∇f = g + (∂g/∂a)ᵀa``.

    Args:
        observation_dim: ``O``.
        action_dim: ``A``.
        num_constraints: ``K``.

    Keyword Args:
        hidden: hidden units per constraint (10 as in Dalal et al.).
        activation: hidden activation, ``"relu"``, ``"tanh"`` or ``"elu"``.
        action_input: the networks read the action too (see above).
        coupled: with ``action_input``, subtract the partner's predicted effect
            ``f_k(o, ā_j)`` (the pair model the model was fitted as).
        partner_observation: each constraint's network reads its partner's
            observation too (see above).
        group: the agents' group in the tensordict (``"agents"``; TorchRL's
            ``PettingZooWrapper`` names MPE's group ``"agent"``).
        observation_key: key read, ``(group, "observation")`` by default.
        out_key: key written, ``(group, "constraint_jacobian")`` by default.
        action_key, constraint_key, partner_key: keys read by the extensions,
            ``(group, "action")``, ``(group, "constraint")`` and
            ``(group, "constraint_partner")`` by default.

    Examples:
        >>> from tensordict import TensorDict
        >>> model = LearnedConstraintModel(6, 2, 3)
        >>> td = TensorDict({("agents", "observation"): torch.randn(4, 5, 6)}, [4])
        >>> model(td)["agents", "constraint_jacobian"].shape
        torch.Size([4, 5, 3, 2])
        >>> model = LearnedConstraintModel(6, 2, 3, action_input=True)
        >>> td["agents", "action"] = torch.rand(4, 5, 2) * 2 - 1
        >>> td["agents", "constraint"] = torch.zeros(4, 5, 3)
        >>> model(td)["agents", "constraint_prediction"].shape
        torch.Size([4, 5, 3])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        num_constraints: int,
        *,
        hidden: int = 10,
        activation: str = "relu",
        action_input: bool = False,
        coupled: bool = False,
        partner_observation: bool = False,
        group: str = "agents",
        observation_key: NestedKey | None = None,
        out_key: NestedKey | None = None,
        action_key: NestedKey | None = None,
        constraint_key: NestedKey | None = None,
        partner_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        self.config = ConstraintModelConfig(
            observation_dim,
            action_dim,
            num_constraints,
            hidden,
            activation,
            bool(action_input),
            bool(coupled),
            bool(partner_observation),
        )
        self.group = group
        self.observation_key = _group_key(group, observation_key, "observation")
        self.out_key = _group_key(group, out_key, "constraint_jacobian")
        self.action_key = _group_key(group, action_key, "action")
        self.constraint_key = _group_key(group, constraint_key, "constraint")
        self.partner_key = _group_key(group, partner_key, "constraint_partner")
        self.prediction_key = (group, "constraint_prediction")
        self.partner_jacobian_key = (group, "constraint_partner_jacobian")
        self.in_keys = [self.observation_key]
        self.out_keys = [self.out_key]
        if action_input:
            self.in_keys += [self.action_key, self.constraint_key]
            self.out_keys += [self.prediction_key]
        if self._reads_partners:
            self.in_keys += [self.partner_key]
        if action_input and coupled:
            self.out_keys += [self.partner_jacobian_key]
        k, i, h, a = num_constraints, self.config.input_dim, hidden, action_dim
        self.weight_in = nn.Parameter(torch.empty(k, i, h))  # [K, I, H]
        self.bias_in = nn.Parameter(torch.empty(k, h))
        self.weight_out = nn.Parameter(torch.empty(k, h, a))  # [K, H, A]
        self.bias_out = nn.Parameter(torch.empty(k, a))
        self.register_buffer("obs_loc", torch.zeros(observation_dim))
        self.register_buffer("obs_scale", torch.ones(observation_dim))
        self.reset_parameters()

    @property
    def _reads_partners(self) -> bool:
        cfg = self.config
        return cfg.partner_observation or (cfg.action_input and cfg.coupled)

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

    def _networks(
        self,
        observation: Tensor,
        action: Tensor | None,
        partner_observation: Tensor | None,
        with_grad: bool,
    ) -> tuple[Tensor, Tensor | None]:
        """The ``K`` networks on ``P`` inputs: ``g`` and, if asked, ``∇_a(gᵀa)``.

        Args:
            observation: ``[P, O]``.
            action: ``None``, one action for every constraint ``[P, A]``, or one per
                constraint ``[P, K, A]`` (a partner's); only with ``action_input``.
            partner_observation: ``[P, K, O]``, only with ``partner_observation``.
            with_grad: also return the action gradient of ``f_k = g_kᵀa``.

        Returns:
            ``g`` ``[K, P, A]`` and ``∇f`` ``[K, P, A]`` (or ``None``).
        """
        cfg = self.config
        obs = (observation - self.obs_loc) / self.obs_scale
        parts = [obs.unsqueeze(0).expand(cfg.num_constraints, -1, -1)]  # [K, P, O]
        if cfg.partner_observation:
            partner = (partner_observation - self.obs_loc) / self.obs_scale  # [P, K, O]
            parts.append(partner.transpose(0, 1))
        if cfg.action_input:
            if action.dim() == 2:
                action = action.unsqueeze(0).expand(cfg.num_constraints, -1, -1)  # [K, P, A]
            else:
                action = action.transpose(0, 1)  # [K, P, A]
            parts.append(action.to(obs.dtype))
        x = torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]  # [K, P, I]
        pre = torch.baddbmm(self.bias_in.unsqueeze(1), x, self.weight_in)  # [K, P, H]
        hidden = _ACTIVATIONS[cfg.activation](pre)
        g = torch.baddbmm(self.bias_out.unsqueeze(1), hidden, self.weight_out)  # [K, P, A]
        if not with_grad:
            return g, None
        if not cfg.action_input:
            return g, g  # f = gᵀa is linear in a
        # ∂f/∂a_m = g_m + Σ_h W1[a_m, h] σ′(pre_h) Σ_j W2[h, j] a_j (the action rows last)
        along = torch.bmm(action, self.weight_out.transpose(1, 2))  # W2 a, [K, P, H]
        weight_action = self.weight_in[:, -cfg.action_dim :, :]  # [K, A, H]
        chain = _DERIVATIVES[cfg.activation](pre) * along  # [K, P, H]
        return g, g + torch.bmm(chain, weight_action.transpose(1, 2))

    def _flatten(
        self, observation: Tensor, action: Tensor | None, partner_observation: Tensor | None
    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """Check the inputs and flatten their leading dims to ``P``."""
        cfg = self.config
        if observation.shape[-1] != cfg.observation_dim:
            raise ValueError(
                f"observation has shape {tuple(observation.shape)}, expected [*, O] with "
                f"O = {cfg.observation_dim}"
            )
        if cfg.action_input and action is None:
            raise ValueError("an action-input model needs the action it is evaluated at")
        if cfg.partner_observation and partner_observation is None:
            raise ValueError("a partner-observation model needs each constraint's partner's")
        lead = observation.dim() - 1
        flat_obs = observation.reshape(-1, cfg.observation_dim)  # [P, O]
        if action is not None:
            action = action.reshape(-1, *action.shape[lead:])  # [P, A] or [P, K, A]
        if partner_observation is not None and cfg.partner_observation:
            partner_observation = partner_observation.reshape(
                -1, cfg.num_constraints, cfg.observation_dim
            )
        return flat_obs, action, partner_observation

    def jacobian(
        self,
        observation: Tensor,
        action: Tensor | None = None,
        partner_observation: Tensor | None = None,
    ) -> Tensor:
        """``g(o; w_k)`` (or ``g(o, a; w_k)``) for every constraint.

        Args:
            observation: ``[*, O]``.
            action: ``[*, A]``, required with ``action_input`` (ignored otherwise).
            partner_observation: ``[*, K, O]``, required with ``partner_observation``.

        Returns:
            ``[*, K, A]``.
        """
        cfg = self.config
        lead = observation.shape[:-1]
        obs, action, partner = self._flatten(observation, action, partner_observation)
        g, _ = self._networks(obs, action if cfg.action_input else None, partner, False)
        return g.transpose(0, 1).reshape(*lead, cfg.num_constraints, cfg.action_dim)

    def linearize(
        self, observation: Tensor, action: Tensor, partner_observation: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """The predicted change ``f_k = g_kᵀa`` and its action gradient ``∇f_k`` at ``a``.

        Without ``action_input`` the gradient is ``g(o; w_k)`` itself.

        Args:
            observation: ``[*, O]``.
            action: ``[*, A]``, or one action per constraint ``[*, K, A]`` (each
                constraint's partner's).
            partner_observation: ``[*, K, O]``, required with ``partner_observation``.

        Returns:
            ``f`` ``[*, K]`` and ``∇f`` ``[*, K, A]``.
        """
        cfg = self.config
        lead = observation.shape[:-1]
        obs, flat, partner = self._flatten(observation, action, partner_observation)
        g, tangent = self._networks(obs, flat if cfg.action_input else None, partner, True)
        along = flat.transpose(0, 1) if flat.dim() == 3 else flat.unsqueeze(0)  # [K | 1, P, A]
        change = (g * along).sum(-1)  # [K, P]
        shape = (*lead, cfg.num_constraints)
        return (
            change.transpose(0, 1).reshape(shape),
            tangent.transpose(0, 1).reshape(*shape, cfg.action_dim),
        )

    def predict(
        self,
        observation: Tensor,
        constraint: Tensor,
        action: Tensor,
        partner_action: Tensor | None = None,
        partner_observation: Tensor | None = None,
    ) -> Tensor:
        """The predicted next constraint values ``c_k + g(o; w_k)ᵀa`` (eq. 2).

        With ``partner_action`` (the action of the agent each constraint couples to,
        zero where there is none) the pair model ``c_k + f_k(o, a) − f_k(o, a_partner)``
        is used instead, ``c_k + g(o; w_k)ᵀ(a − a_partner)`` without ``action_input``:
        a pair distance's jacobian in the partner's action is the negated one, the
        convention of :func:`~torchrl_safe_marl.safety.projection.joint_projection`.

        Args:
            observation: ``[*, O]``.
            constraint: ``[*, K]``.
            action: ``[*, A]``.
            partner_action: ``[*, K, A]`` or ``None``.
            partner_observation: ``[*, K, O]``, required with ``partner_observation``.

        Returns:
            ``[*, K]``.
        """
        if not self.config.action_input:
            relative = action.unsqueeze(-2)
            if partner_action is not None:
                relative = relative - partner_action
            g = self.jacobian(observation, partner_observation=partner_observation)
            return constraint + (g * relative).sum(-1)
        change, _ = self.linearize(observation, action, partner_observation)
        if partner_action is not None:
            change = change - self.linearize(observation, partner_action, partner_observation)[0]
        return constraint + change

    def loss(
        self,
        observation: Tensor,
        action: Tensor,
        constraint: Tensor,
        next_constraint: Tensor,
        reduction: str = "mean",
        partner_action: Tensor | None = None,
        partner_observation: Tensor | None = None,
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
            partner_observation: ``[*, K, O]``, see :meth:`predict`.

        Returns:
            the loss.
        """
        prediction = self.predict(
            observation, constraint, action, partner_action, partner_observation
        )
        error = (next_constraint - prediction).square()
        if reduction == "none":
            return error
        if reduction == "sum":
            return error.sum()
        if reduction == "mean":
            return error.mean()
        raise ValueError(f"unknown reduction {reduction!r}; known: 'mean', 'sum', 'none'")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        observation = tensordict.get(self.observation_key)  # [*, N, O]
        partner_observation = has_partner = index = None
        if self._reads_partners:
            partner = tensordict.get(self.partner_key)  # [*, N, K]
            has_partner = (partner >= 0).unsqueeze(-1)  # [*, N, K, 1]
            index = partner.clamp_min(0)
        if cfg.partner_observation:
            partner_observation = gather_agents(observation, index) * has_partner  # [*, N, K, O]
        if not cfg.action_input:
            jacobian = self.jacobian(observation, partner_observation=partner_observation)
            tensordict.set(self.out_key, jacobian)
            return tensordict
        action = tensordict.get(self.action_key)  # ā, [*, N, A]
        change, jacobian = self.linearize(observation, action, partner_observation)
        prediction = tensordict.get(self.constraint_key) + change  # [*, N, K]
        tensordict.set(self.out_key, jacobian)  # [*, N, K, A]
        if cfg.coupled:
            partner_action = gather_agents(action, index) * has_partner  # [*, N, K, A]
            partner_change, partner_jacobian = self.linearize(
                observation, partner_action, partner_observation
            )
            prediction = prediction - partner_change  # f(o, 0) = 0 where there is none
            tensordict.set(self.partner_jacobian_key, -partner_jacobian * has_partner)
        tensordict.set(self.prediction_key, prediction)
        return tensordict

    def save(self, path: str | Path) -> None:
        """Save the weights and the configuration that rebuilds the model.

        The file holds data only (tensors, numbers, strings, tuples of strings), written
        to a temporary file and renamed, so that it is never left truncated
        (:func:`~torchrl_safe_marl.data_files.save_data`).

        Raises:
            CheckpointError: one line naming the file and the cause (and the free space,
                for a full disk), when it cannot be written.
        """
        keys = {
            "group": self.group,
            "observation_key": self.observation_key,
            "out_key": self.out_key,
            "action_key": self.action_key,
            "constraint_key": self.constraint_key,
            "partner_key": self.partner_key,
        }
        save_data(
            path,
            {"config": asdict(self.config), "keys": keys, "state_dict": self.state_dict()},
            "constraint model",
        )

    @classmethod
    def load(cls, path: str | Path, **key_overrides: NestedKey) -> LearnedConstraintModel:
        """Rebuild a model saved with :meth:`save`.

        Files saved before the extensions existed load as observation-only models, and
        files saved when the model wrote ``(group, "constraint_grad")`` write
        ``(group, "constraint_jacobian")`` instead.

        The file is read with ``torch.load(weights_only=True)``
        (:func:`~torchrl_safe_marl.data_files.read_data`): nothing in it runs.

        Args:
            path: the file.
            **key_overrides: ``group=``, ``observation_key=``, ``out_key=``,
                ``action_key=``, ``constraint_key=`` or ``partner_key=`` to read and
                write other keys than the saved ones.

        Raises:
            CheckpointError: one line naming the file, when it is missing, truncated,
                corrupted, holds anything but data or is not a saved constraint model.
        """
        payload = read_data(path, "constraint model")
        if not (
            isinstance(payload, dict)
            and isinstance(payload.get("config"), dict)
            and isinstance(payload.get("keys"), dict)
            and isinstance(payload.get("state_dict"), dict)
        ):
            raise CheckpointError(
                f"{path} is not a saved constraint model (no config, keys and state_dict)"
            )
        config = payload["config"]
        keys = dict(payload["keys"])
        observation_key = keys.get("observation_key")
        if "group" not in keys and isinstance(observation_key, tuple) and len(observation_key) == 2:
            keys["group"] = observation_key[0]  # a file saved without its group
        out_key = keys.get("out_key")
        if isinstance(out_key, tuple) and out_key[-1] == "constraint_grad":
            keys["out_key"] = (*out_key[:-1], "constraint_jacobian")  # the key's former name
        if "group" in key_overrides:
            keys = {}
        keys.update(key_overrides)
        model = cls(
            config["observation_dim"],
            config["action_dim"],
            config["num_constraints"],
            hidden=config["hidden"],
            activation=config["activation"],
            action_input=config.get("action_input", False),
            coupled=config.get("coupled", False),
            partner_observation=config.get("partner_observation", False),
            **keys,
        )
        try:
            model.load_state_dict(payload["state_dict"])
        except RuntimeError as error:
            first = next((line.strip() for line in str(error).splitlines()[1:] if line.strip()), "")
            raise CheckpointError(
                f"{path}: the saved weights do not fit the saved config: {first[:200]}"
            ) from None
        return model


class AnalyticConstraintModel(TensorDictModuleBase):
    """The environment's own first-order model of its constraints.

    Where the force is linear in the action, the env writes ``∂c_k(s')/∂a_i`` itself
    as ``(group, "constraint_jacobian")`` ``[*, N, K, A]``, the key the safety layer
    reads, and this model only checks that it is there.

    With an ``actuator`` (a force not linear in the action, such as the UAV's
    thrust pointed by pitch and yaw), the env writes the jacobian in the force,
    ``J = ∂c_k(s')/∂F`` ``(group, "constraint_force_jacobian")`` ``[*, N, K, D]``, and
    the model linearizes at the action it reads, ``ā`` (the proposal ``ã``, or the
    layer's last iterate when it re-linearizes)::

        c_k(s') ≈ ĉ_k + g_kᵀ(a_i − ā_i),   g_k = J_k·∂F/∂a(ā_i),
        ĉ_k = c_k + J_k·(F(ā_i) − F(ā_j))   (j the constraint's partner, if any)

    with the partner held at its own ``ā_j``. It writes ``g`` under ``out_key``,
    ``ĉ`` under ``(group, "constraint_prediction")`` and the partner's jacobian
    ``−J_k·∂F/∂a(ā_j)`` under ``(group, "constraint_partner_jacobian")`` (read by the
    joint projection).

    Keyword Args:
        group: the agents' group.
        actuator: the force map, ``None`` for an env that writes ``∂c/∂a``.
        jacobian_key: key read, ``(group, "constraint_jacobian")`` without an actuator
            and ``(group, "constraint_force_jacobian")`` with one.
        out_key: key of ``g``, ``(group, "constraint_jacobian")`` by default; without
            an actuator the jacobian read is copied there only if the keys differ.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "constraint_jacobian"): torch.ones(2, 3, 4, 2)}, [2])
        >>> AnalyticConstraintModel()(td)["agents", "constraint_jacobian"].shape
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
        self.out_key = _group_key(group, out_key, "constraint_jacobian")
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
        self.partner_jacobian_key = (group, "constraint_partner_jacobian")
        self.in_keys = [self.jacobian_key, self.constraint_key, self.partner_key, self.action_key]
        self.out_keys = [self.out_key, self.prediction_key, self.partner_jacobian_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        given = tensordict.get(self.jacobian_key, None)  # ∂c/∂a, or ∂c/∂F with an actuator
        if given is None:
            raise KeyError(
                f"{self.jacobian_key} not found: the analytic constraint model needs an env "
                "that writes its constraint jacobian (use LearnedConstraintModel otherwise)"
            )
        if self.actuator is None:
            if self.out_key != self.jacobian_key:
                tensordict.set(self.out_key, given)
            return tensordict
        force_jacobian = given  # J, [*, N, K, D]
        action = tensordict.get(self.action_key)  # ā, [*, N, A]
        partner = tensordict.get(self.partner_key)  # [*, N, K]
        force = self.actuator.force(action)  # [*, N, D]
        actuator_jacobian = self.actuator.jacobian(action)  # ∂F/∂a, [*, N, D, A]
        has_partner = (partner >= 0).unsqueeze(-1)  # [*, N, K, 1]
        index = partner.clamp_min(0)
        partner_force = gather_agents(force, index) * has_partner  # [*, N, K, D]
        partner_actuator_jacobian = gather_agents(actuator_jacobian, index)  # [*, N, K, D, A]
        relative_force = force.unsqueeze(-2) - partner_force
        prediction = tensordict.get(self.constraint_key) + (force_jacobian * relative_force).sum(-1)
        jacobian = (force_jacobian.unsqueeze(-1) * actuator_jacobian.unsqueeze(-3)).sum(-2)
        partner_jacobian = (
            -(force_jacobian.unsqueeze(-1) * partner_actuator_jacobian).sum(-2) * has_partner
        )
        tensordict.set(self.out_key, jacobian)  # [*, N, K, A]
        tensordict.set(self.prediction_key, prediction)
        tensordict.set(self.partner_jacobian_key, partner_jacobian)
        return tensordict


def gather_agents(values: Tensor, index: Tensor) -> Tensor:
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
