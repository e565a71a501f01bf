"""The safety layer as a policy module and as an environment transform.

Dalal et al. (2018, arXiv 1801.08757) put a layer on top of the policy that replaces
its action ``ã`` by the closest action satisfying the linearized constraints,

    a* = argmin_a ½‖a − ã‖²   s.t.   c_k(s) + g_kᵀa ≤ C_k   for every k        (eq. 4)

(:mod:`~torchrl_safe_marl.safety.projection` solves it). Two placements:

* :class:`SafetyLayer` is a TensorDict module appended to the policy after the
  exploration noise, ``TensorDictSequential(actor, noise, layer)``, so exploration is
  safe too. It overwrites ``(group, "action")`` with ``a*``: the env, the replay
  buffer and so the critic ``Q(o, a)`` see the executed action ``a*`` (Safe-MADDPG
  stores ``a*``; an algorithm may store ``ã`` instead); the actor loss recomputes its
  own actions from the actor alone.
* :class:`SafetyTransform` wraps the same layer as an inverse env transform, so any
  TorchRL env with a constraint key (or a ``constraint_fn``) is made safe without
  touching the policy. It rewrites the action on its way to ``env.step`` and, by
  default, writes ``a*`` back into the caller's action tensor, so that ``rollout``
  and collectors (hence the replay buffer and the critic) hold the executed action
  ``a*`` under ``(group, "action")`` rather than the policy's ``ã``.

Both placements report the same entries at the same keys, ``("next", group,
"safety", name)``: the proposal ``action_raw`` (``ã``), the multipliers ``lambda``,
``intervened``, ``correction`` and ``violation``. They describe the transition the
corrected action starts, as the reward does, and ``"next"`` is where a transform can
add to a step's output; the module writes there too, and ``EnvBase.step`` keeps what
its input already holds under ``"next"``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_safe_marl.modules import action_bounds_from_spec
from torchrl_safe_marl.safety.constraint_model import gather_agents
from torchrl_safe_marl.safety.projection import (
    DEFAULT_MAX_ITER,
    DEFAULT_TOL,
    ProjectionResult,
    closed_form_projection,
    joint_projection,
    qp_projection,
)

__all__ = ["REPORTS", "SOLVERS", "SafetyLayer", "SafetyTransform"]

SOLVERS = ("closed_form", "qp", "joint")
REPORTS = ("action_raw", "lambda", "intervened", "correction", "violation")  # under safety_key

ConstraintFn = Callable[[TensorDictBase], tuple[Tensor, ...]]


def _key(group: str, key: NestedKey | None, *default: str) -> NestedKey:
    return (group, *default) if key is None else key


class SafetyLayer(TensorDictModuleBase):
    """Projects the agents' actions onto their linearized safety constraints.

    Reads the action ``ã`` ``[*, N, A]``, the constraint values ``c`` ``[*, N, K]``
    (safe iff ``c_k ≤ C_k``) and their jacobian ``g = ∂c/∂a`` ``[*, N, K, A]``, which the
    ``constraint_model`` writes from its own inputs (the observation for
    :class:`~torchrl_safe_marl.safety.constraint_model.LearnedConstraintModel`, the
    env's jacobian for
    :class:`~torchrl_safe_marl.safety.constraint_model.AnalyticConstraintModel`) or
    which the tensordict already holds when there is no model. It writes

    * ``(group, "action")``: the corrected action ``a*`` (``[*, N, A]``),

    and its reports under ``safety_key``, by default ``("next", group, "safety")``
    (see the module docstring):

    * ``action_raw``: the action it received ``ã``,
    * ``lambda``: the multipliers ``λ`` ``[*, N, K]``,
    * ``intervened``: whether the layer moved the action beyond clipping it to the
      box, ``[*, N, 1]`` bool,
    * ``correction``: ``‖a* − ã‖`` ``[*, N, 1]``,
    * ``violation``: ``max_k [c_k + g_kᵀa* − C_k]⁺`` ``[*, N, 1]``, the linearized
      violation left (non-zero only when the constraints cannot all be met).

    Placed after the exploration module in the policy, the executed, stored and
    critic-evaluated action is ``a*``; see the module docstring.

    Args:
        constraint_model: a TensorDict module writing ``jacobian_key``; ``None`` when the
            tensordict already holds the jacobian.

    Keyword Args:
        group: the agents' group (``"agents"``; TorchRL's ``PettingZooWrapper`` names
            MPE's group ``"agent"``).
        solver: ``"closed_form"`` (Dalal et al.'s proposition 1: one active
            constraint, no box, the result clipped to the box), ``"qp"`` (each agent's
            exact projection onto all its constraints and the box) or ``"joint"``
            (all agents of an env at once, for constraints coupling two agents).
        soft: add slacks ``ε ≥ 0`` penalised by ``ρ‖ε‖₁`` (Sheebaelhamd et al. 2021),
            so that the projection always exists (``"qp"`` and ``"joint"``).
        rho: the slack penalty ``ρ``.
        thresholds: ``C_k``, a float or ``K`` values (0: safe iff ``c ≤ 0``).
        margin: tightens every threshold to ``C_k − margin``, a buffer against the
            linearization error.
        low: lower action bound (float or tensor broadcastable to ``[N, A]``).
        high: upper action bound.
        action_spec: a ``Bounded`` spec to take ``low``/``high`` from instead.
        tol: solver tolerance (constraint units).
        max_iter: iteration cap of the exact solvers.
        intervention_tol: smallest change of the clipped action counted as an
            intervention.
        iterations: sequential linearization: the constraint model is linearized at
            the proposal ``ã``, the projection solved, and for each further iteration
            the model linearized again at the last ``a*`` and ``ã`` projected again
            (only where the model reads the action, i.e. where the action acts
            nonlinearly; the ``"qp"`` solver then also holds each pair partner at its
            last iterate).
        action_key, constraint_key, jacobian_key, partner_key, safety_key: the keys,
            by default ``(group, "action")``, ``(group, "constraint")``, the model's
            output key or ``(group, "constraint_jacobian")``,
            ``(group, "constraint_partner")`` (read by ``"joint"``) and
            ``("next", group, "safety")``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_safe_marl.safety import AnalyticConstraintModel
        >>> layer = SafetyLayer(AnalyticConstraintModel(), solver="qp")
        >>> td = TensorDict({
        ...     ("agents", "action"): torch.tensor([[[1.0, 0.0]]]),
        ...     ("agents", "constraint"): torch.tensor([[[0.0]]]),
        ...     ("agents", "constraint_jacobian"): torch.tensor([[[[0.5, 0.0]]]]),
        ... }, [1])
        >>> td = layer(td)
        >>> td["agents", "action"]
        tensor([[[0., 0.]]])
        >>> td["next", "agents", "safety", "action_raw"]
        tensor([[[1., 0.]]])
    """

    def __init__(
        self,
        constraint_model: TensorDictModuleBase | None = None,
        *,
        group: str = "agents",
        solver: str = "qp",
        soft: bool = True,
        rho: float = 100.0,
        thresholds: float | Sequence[float] | Tensor = 0.0,
        margin: float = 0.0,
        low: float | Tensor | None = -1.0,
        high: float | Tensor | None = 1.0,
        action_spec: TensorSpec | None = None,
        tol: float = DEFAULT_TOL,
        max_iter: int = DEFAULT_MAX_ITER,
        intervention_tol: float = 1e-6,
        iterations: int = 1,
        action_key: NestedKey | None = None,
        constraint_key: NestedKey | None = None,
        jacobian_key: NestedKey | None = None,
        partner_key: NestedKey | None = None,
        safety_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver {solver!r}; known solvers: {', '.join(SOLVERS)}")
        if not rho > 0:
            raise ValueError(f"rho must be positive, got {rho}")
        if int(iterations) < 1:
            raise ValueError(f"iterations must be at least 1, got {iterations}")
        self.iterations = int(iterations)
        self.constraint_model = constraint_model
        self.group = group
        self.solver = solver
        self.soft = bool(soft)
        self.rho = float(rho)
        self.margin = float(margin)
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self.intervention_tol = float(intervention_tol)
        self.action_key = _key(group, action_key, "action")
        self.constraint_key = _key(group, constraint_key, "constraint")
        if jacobian_key is None and constraint_model is not None:
            jacobian_key = constraint_model.out_keys[0]
        self.jacobian_key = _key(group, jacobian_key, "constraint_jacobian")
        self.partner_key = _key(group, partner_key, "constraint_partner")
        self.prediction_key = (group, "constraint_prediction")
        self.partner_jacobian_key = (group, "constraint_partner_jacobian")
        # a model that reads the action linearizes at it: the layer can re-linearize
        self.linearizes_at_action = constraint_model is not None and self.action_key in list(
            constraint_model.in_keys
        )
        safety = ("next", group, "safety") if safety_key is None else safety_key
        self.safety_key = (safety,) if isinstance(safety, str) else tuple(safety)
        self.report_keys = {name: (*self.safety_key, name) for name in REPORTS}
        if action_spec is not None:
            low, high = action_bounds_from_spec(action_spec, shared=True)
        self.register_buffer("thresholds", torch.as_tensor(thresholds, dtype=torch.float32))
        self.register_buffer("low", None if low is None else torch.as_tensor(low).float())
        self.register_buffer("high", None if high is None else torch.as_tensor(high).float())
        model_keys = [] if constraint_model is None else list(constraint_model.in_keys)
        jacobian_in = [] if constraint_model is not None else [self.jacobian_key]
        partner_in = [self.partner_key] if solver == "joint" else []
        self.in_keys = [
            *model_keys,
            *jacobian_in,
            self.constraint_key,
            self.action_key,
            *partner_in,
        ]
        model_out = [] if constraint_model is None else list(constraint_model.out_keys)
        self.out_keys = [
            *model_out,
            self.action_key,
            *self.report_keys.values(),
        ]

    def extra_repr(self) -> str:
        return (
            f"solver={self.solver!r}, soft={self.soft}, rho={self.rho}, margin={self.margin}, "
            f"iterations={self.iterations}, group={self.group!r}"
        )

    def project(
        self,
        action: Tensor,
        constraint: Tensor,
        jacobian: Tensor,
        partner: Tensor | None = None,
        partner_jacobian: Tensor | None = None,
    ) -> ProjectionResult:
        """The projection of ``action`` ``[*, N, A]``, without reading a tensordict.

        Args:
            action: ``ã``, ``[*, N, A]``.
            constraint: ``c``, ``[*, N, K]``.
            jacobian: ``g``, ``[*, N, K, A]``.
            partner: ``[*, N, K]`` partner indices (``"joint"`` only; ``None``: none).
            partner_jacobian: ``∂c/∂a`` of each constraint's partner ``[*, N, K, A]``
                (``"joint"`` only; ``None``: the negated ``jacobian``).

        Returns:
            the :class:`~torchrl_safe_marl.safety.projection.ProjectionResult`, the
            action clipped to the box for ``"closed_form"``.
        """
        threshold = self.thresholds.to(constraint.dtype) - self.margin
        low = None if self.low is None else self.low.to(action.dtype)
        high = None if self.high is None else self.high.to(action.dtype)
        options = {"tol": self.tol, "max_iter": self.max_iter, "soft": self.soft, "rho": self.rho}
        if self.solver == "closed_form":
            out = closed_form_projection(action, constraint, jacobian, threshold, tol=self.tol)
            clipped = out.action
            if low is not None:
                clipped = torch.maximum(clipped, low)
            if high is not None:
                clipped = torch.minimum(clipped, high)
            excess = constraint + (jacobian * clipped.unsqueeze(-2)).sum(-1) - threshold
            violation = torch.relu(excess).amax(-1) if excess.shape[-1] else excess.sum(-1) * 0
            return out._replace(action=clipped, violation=violation, feasible=violation <= self.tol)
        if self.solver == "qp":
            return qp_projection(
                action, constraint, jacobian, threshold, low=low, high=high, **options
            )
        if partner is None:
            partner = torch.full(constraint.shape, -1, dtype=torch.long, device=constraint.device)
        return joint_projection(
            action,
            constraint,
            jacobian,
            partner,
            partner_jacobian,
            threshold,
            low=low,
            high=high,
            **options,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.correct(tensordict)

    def correct(self, tensordict: TensorDictBase, use_model: bool = True) -> TensorDictBase:
        """Correct the action of ``tensordict`` in place (see the class docstring).

        Args:
            tensordict: holds the action, the constraint values and the inputs of the
                constraint model (or the jacobian under ``jacobian_key``).
            use_model: run the constraint model first (``False`` when the
                jacobian was written by someone else).

        Returns:
            ``tensordict``.
        """
        action = tensordict.get(self.action_key)
        iterations = self.iterations if use_model and self.linearizes_at_action else 1
        point = action  # the linearization point ā: ã, then each iterate a*
        for _ in range(iterations):
            if use_model and self.constraint_model is not None:
                tensordict.set(self.action_key, point)
                tensordict = self.constraint_model(tensordict)
            out = self._project_linearized(tensordict, action, point)
            point = out.action
        clipped = action
        if self.low is not None:
            clipped = torch.maximum(clipped, self.low.to(action.dtype))
        if self.high is not None:
            clipped = torch.minimum(clipped, self.high.to(action.dtype))
        change = (out.action - clipped).norm(dim=-1, keepdim=True)
        reports = {
            "action_raw": action,
            "lambda": out.multipliers,
            "intervened": change > self.intervention_tol,
            "correction": (out.action - action).norm(dim=-1, keepdim=True),
            "violation": out.violation.unsqueeze(-1),
        }
        tensordict.set(self.action_key, out.action)
        for name, value in reports.items():
            tensordict.set(self.report_keys[name], value)
        return tensordict

    def _project_linearized(
        self, tensordict: TensorDictBase, action: Tensor, point: Tensor
    ) -> ProjectionResult:
        """Project ``action`` onto the constraints linearized at ``point``.

        A model that linearizes at ``ā = point`` writes the predicted next values
        ``ĉ`` there (``(group, "constraint_prediction")``); ``ĉ + gᵀ(a − ā) ≤ C`` is
        ``(ĉ − gᵀā) + gᵀa ≤ C``, the projection's form. Without a prediction the
        model is linear in the action, ``ĉ = c + gᵀā``, and the offset is ``c``.
        """
        constraint = tensordict.get(self.constraint_key)
        jacobian = tensordict.get(self.jacobian_key, None)
        if jacobian is None:
            raise KeyError(
                f"{self.jacobian_key} not found: give the layer a constraint model or write the "
                "constraint jacobian into the tensordict"
            )
        joint = self.solver == "joint"
        partner = tensordict.get(self.partner_key, None) if joint else None
        partner_jacobian = tensordict.get(self.partner_jacobian_key, None) if joint else None
        prediction = tensordict.get(self.prediction_key, None)
        if prediction is not None:
            constraint = prediction - (jacobian * point.unsqueeze(-2)).sum(-1)
            if joint and partner_jacobian is not None:
                partner_point = gather_agents(point, partner.clamp_min(0))  # [*, N, K, A]
                constraint = constraint - (partner_jacobian * partner_point).sum(-1)
        return self.project(action, constraint, jacobian, partner, partner_jacobian)


class SafetyTransform(Transform):
    """:class:`SafetyLayer` as an env transform: safe actions without touching the policy.

    On the inverse path (``_inv_call``, run by ``TransformedEnv`` before
    ``base_env.step``) the action of the tensordict is replaced by the layer's
    ``a*``; the constraint values ``c(s_t)`` and their jacobian are read from the same
    tensordict, i.e. the observation of time ``t`` that the env wrote at reset or at
    the previous step, or computed from it by ``constraint_fn``.

    ``TransformedEnv`` hands ``_inv_call`` a shallow copy of the caller's tensordict,
    so a new action set there reaches the base env but not the rollout, whose
    ``(group, "action")`` would keep the policy's ``ã``. With
    ``record_executed_action=True`` (the default) the transform also copies ``a*``
    into the caller's action tensor, which the copy shares: ``env.step``,
    ``env.rollout`` and collectors then return, and replay buffers store, the
    executed action ``a*`` under ``(group, "action")``, so the critic learns
    ``Q(o, a*)``. (This needs the transform to run in the process that steps the
    env: put it outside ``ParallelEnv``/``SerialEnv`` rather than inside a worker.)

    The transform reports what the layer does at the same keys as the layer in a
    policy, ``("next", group, "safety", name)`` for ``name`` in :data:`REPORTS`
    (``action_raw``, the policy's ``ã``; ``lambda`` ``[*, N, K]``; ``intervened``,
    ``correction`` and ``violation`` ``[*, N, 1]``), declared as observations: in a
    rollout the entry of step ``t`` describes the correction of the action taken at
    ``t`` (zeros after a reset).

    Args:
        layer: the safety layer (its keys, solver and thresholds are used); its
            ``safety_key`` must lie under ``"next"``, where a transform can report.

    Keyword Args:
        constraint_fn: ``constraint_fn(tensordict) -> (c [*, N, K], jacobian [*, N, K, A]
            or None[, partner [*, N, K]])`` computing the constraints from the
            tensordict when the env does not write them; with ``None`` as jacobian the
            layer's constraint model computes the jacobian, and the optional
            partner indices feed the ``"joint"`` solver.
        num_constraints: ``K`` for the specs when the env's observation spec has no
            ``layer.constraint_key`` (by default ``constraint_fn`` is evaluated once on
            the env's fake tensordict to find it).
        record_executed_action: write ``a*`` back into the caller's action tensor.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> from torchrl_safe_marl.safety import AnalyticConstraintModel, SafetyLayer
        >>> env = TransformedEnv(
        ...     ParticleEnv("navigation", num_envs=4, n_agents=3, seed=0),
        ...     SafetyTransform(SafetyLayer(AnalyticConstraintModel())),
        ... )
        >>> rollout = env.rollout(5)
        >>> rollout["next", "agents", "safety", "lambda"].shape[:3]
        torch.Size([4, 5, 3])
    """

    def __init__(
        self,
        layer: SafetyLayer,
        *,
        constraint_fn: ConstraintFn | None = None,
        num_constraints: int | None = None,
        record_executed_action: bool = True,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.layer = layer
        self.constraint_fn = constraint_fn
        self.num_constraints = num_constraints
        self.record_executed_action = record_executed_action
        if layer.safety_key[0] != "next" or len(layer.safety_key) < 2:
            raise ValueError(
                f"the layer's safety_key {layer.safety_key} is not under 'next': a transform "
                "can only add to a step's output"
            )
        # the same entries, as keys of the step's output (its "next")
        self.report_keys = {name: key[1:] for name, key in layer.report_keys.items()}
        self._warned = False

    # -------------------------------------------------------------------- inverse path

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.layer.action_key)
        use_model = True
        if self.constraint_fn is not None:
            constraint, jacobian, *partner = self.constraint_fn(tensordict)
            tensordict.set(self.layer.constraint_key, constraint)
            if jacobian is not None:
                tensordict.set(self.layer.jacobian_key, jacobian)
                use_model = False
            if partner and partner[0] is not None:
                tensordict.set(self.layer.partner_key, partner[0])
        policy_action = action.clone()  # _record overwrites the caller's tensor with a*
        tensordict = self.layer.correct(tensordict, use_model=use_model)
        tensordict.set(self.layer.report_keys["action_raw"], policy_action)
        if self.record_executed_action:
            self._record(action, tensordict.get(self.layer.action_key))
        return tensordict

    def _record(self, caller_action: Tensor, safe_action: Tensor) -> None:
        """Copy ``a*`` into the caller's action tensor (shared with the shallow copy)."""
        try:
            with torch.no_grad():
                caller_action.copy_(safe_action.to(caller_action.dtype))
        except RuntimeError as error:  # e.g. an expanded or grad-requiring tensor
            if not self._warned:
                warnings.warn(
                    f"SafetyTransform could not record the executed action ({error}); the "
                    "rollout keeps the policy's action",
                    stacklevel=3,
                )
                self._warned = True

    # ------------------------------------------------------------------- forward path

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # ``tensordict`` is the copy the inverse path corrected: its reports move to the output
        for name, source in self.layer.report_keys.items():
            value = tensordict.get(source, None)
            if value is not None:
                next_tensordict.set(self.report_keys[name], value)
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        for key, spec in self._report_specs(self.parent.full_observation_spec).items():
            tensordict_reset.set(key, spec.zero())
        return tensordict_reset

    def _report_specs(self, observation_spec: Composite) -> dict[NestedKey, TensorSpec]:
        layer = self.layer
        action_spec = self.parent.full_action_spec[layer.action_key]
        *lead, n_actions = action_spec.shape
        if layer.constraint_key in observation_spec.keys(True, True):
            n_constraints = observation_spec[layer.constraint_key].shape[-1]
        elif self.num_constraints is not None:
            n_constraints = self.num_constraints
        elif self.constraint_fn is not None:  # evaluate it once on the env's fake data
            self.num_constraints = self.constraint_fn(self.parent.fake_tensordict())[0].shape[-1]
            n_constraints = self.num_constraints
        else:
            raise ValueError(
                f"{layer.constraint_key} is not in the env's observation spec and there is "
                "no constraint_fn: the transform cannot find the constraints"
            )
        device = action_spec.device
        keys = self.report_keys
        return {
            keys["action_raw"]: Unbounded((*lead, n_actions), device=device),
            keys["lambda"]: Unbounded((*lead, n_constraints), device=device),
            keys["intervened"]: Unbounded((*lead, 1), dtype=torch.bool, device=device),
            keys["correction"]: Unbounded((*lead, 1), device=device),
            keys["violation"]: Unbounded((*lead, 1), device=device),
        }

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, spec in self._report_specs(observation_spec).items():
            observation_spec[key] = spec
        return observation_spec
