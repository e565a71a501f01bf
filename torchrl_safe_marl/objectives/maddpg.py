"""The MADDPG loss of Lowe et al. 2017 (arXiv 1706.02275) as a TorchRL :class:`~torchrl.objectives.LossModule`."""

from __future__ import annotations

from copy import deepcopy
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey, expand_right, unravel_key
from torchrl.modules.tensordict_module.actors import ActorCriticWrapper
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import (
    ValueEstimators,
    dispatch_value_estimator,
    distance_loss,
)

__all__ = ["OTHERS_ACTIONS", "MADDPGLoss"]

# ``others_actions`` (``algo.others_actions``): where the critic's other agents' actions come from
OTHERS_ACTIONS = ("batch", "policy")
_SUBSTITUTIONS = ("auto", "joint")


class MADDPGLoss(LossModule):
    r"""The MADDPG loss (Lowe et al. 2017, Algorithm 1).

    For every agent ``i`` of a group of ``N`` agents, with a minibatch of
    transitions :math:`(x, a, r, x')` from the replay buffer,

    .. math::
        y_i = r_i + \gamma (1 - d)\, Q'_i\big(x', \mu'_1(o'_1), \ldots, \mu'_N(o'_N)\big),

    .. math::
        \mathcal{L}(\phi_i) = \mathbb{E}\big[(Q_i(x, a_1, \ldots, a_N) - y_i)^2\big],

    .. math::
        \mathcal{L}(\theta_i) = -\mathbb{E}\big[Q_i(x, a_1, \ldots, \mu_i(o_i), \ldots, a_N)\big]
        + c \,\mathbb{E}\big[u_i^2\big],

    where :math:`\mu'` and :math:`Q'` are the target networks, :math:`d` is the
    ``terminated`` flag (a truncated episode still bootstraps), the other agents'
    actions :math:`a_j, j \neq i` in the actor loss are **the ones of the replay
    batch** (eq. 6 of the paper), and :math:`u_i` is the actor's output before
    its tanh (the policy regularizer of the reference implementation, ``c = 1e-3``
    there). The losses are averaged over the batch and the agents.

    The ``N`` substituted joint actions of the actor loss are evaluated in one
    critic call. A critic with an ``own_action_key`` attribute (those of
    :mod:`torchrl_safe_marl.modules.critics`) receives the replay actions under
    the action key and :math:`\mu(o)` under ``own_action_key``, and returns
    :math:`Q_i` with agent ``i``'s own action substituted. Any other critic is
    called on a tensordict with one more batch dim, whose entry ``i`` holds the
    joint action :math:`(a_1, \ldots, \mu_i(o_i), \ldots, a_N)`: it must accept
    extra leading batch dims (``MultiAgentMLP`` critics do), and the diagonal
    :math:`Q_i` of its ``[*, N, N, 1]`` output is kept.

    A critic that looks up each agent's nearest neighbours (one with a
    ``find_neighbours`` method and a ``neighbour_index_key``, as
    :class:`~torchrl_safe_marl.modules.KNNCritic`) has them found once per state of
    the minibatch: the loss searches :math:`x` and :math:`x'` once each and writes
    the indices at the critic's ``neighbour_index_key`` of every critic call on that
    state (the online value and the actor loss on :math:`x`, the target on
    :math:`x'`), in the loss's own copies of the batch.

    Args:
        actor_network (TensorDictModuleBase): the deterministic actors, reading the
            observations and writing ``(group, "action")`` of shape ``[*, N, A]``
            (e.g. :func:`torchrl_safe_marl.modules.make_actor`).
        value_network (TensorDictModuleBase): the critics, reading the keys of
            their ``in_keys`` (among which ``(group, "action")``) and writing
            ``(group, "state_action_value")`` of shape ``[*, N, 1]``
            (e.g. :func:`torchrl_safe_marl.modules.make_critic`).

    Keyword Args:
        group (str): the agent group whose keys the loss reads. Defaults to
            ``"agents"``; TorchRL's ``PettingZooWrapper`` names the MPE group ``"agent"``.
            Individual keys can be changed afterwards with :meth:`set_keys`.
        others_actions (str): where the other agents' actions of the actor loss
            come from. ``"batch"`` (default): the replay batch, as in Lowe et al.
            ``"policy"``: every agent's current policy, :math:`-\mathbb{E}[\frac1N\sum_j
            Q_j(x, \mu_1(o_1), \ldots, \mu_N(o_N))]`, which is what TorchRL's
            ``DDPGLoss`` computes with a centralized critic (agent ``i`` then gets
            the gradients of all the :math:`Q_j`).
        substitution (str): ``"auto"`` (default) uses the critic's ``own_action_key``
            when it has one, ``"joint"`` always builds the ``[*, N, N, A]`` joint
            actions. Both give the same loss.
        loss_function (str): ``"l2"``, ``"l1"`` or ``"smooth_l1"`` for the critic.
            Defaults to ``"l2"``.
        policy_reg_coef (float): :math:`c` above. Defaults to ``0.0``; a positive value
            needs the actor to write its pre-tanh output to the ``action_preact``
            key (``make_actor(..., write_preactivation=True)``).
        delay_actor (bool): use target actors :math:`\mu'`. Defaults to ``True``.
        delay_value (bool): use target critics :math:`Q'`. Defaults to ``True``.
        reduction (str, optional): ``"mean"`` (default), ``"sum"`` or ``"none"``.
        use_prioritized_weights (str or bool): weight the losses by the
            ``priority_weight`` entry of a prioritized replay buffer when present
            (``"auto"``, default), always (``True``) or never (``False``).

    The discount is set with :meth:`make_value_estimator` (TD(0) by default, as
    in ``DDPGLoss``; the paper's γ is 0.95, TorchRL's default 0.99), and the
    targets follow the online networks through TorchRL's
    :class:`~torchrl.objectives.SoftUpdate`. Gradient clipping is done in the
    training step, e.g. ``torch.nn.utils.clip_grad_norm_(loss.actor_network_params.values(True, True), 0.5)``
    (the reference implementation clips at 0.5).

    The reward is read per agent at ``("next", group, "reward")`` ``[*, N, 1]``;
    ``done`` and ``terminated`` at ``("next", group, ...)`` ``[*, N, 1]``, or, when the
    group has none, at the root ``("next", "done")`` ``[*, 1]``, expanded to every agent.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate, ValueEstimators
        >>> from torchrl_safe_marl.modules import make_actor, make_critic
        >>> n_agents, n_obs, n_act, batch = 3, 6, 2, [16]
        >>> actor = make_actor(n_obs, n_act, n_agents)
        >>> critic = make_critic("centralized", n_obs, n_act, n_agents)
        >>> loss = MADDPGLoss(actor, critic)
        >>> loss.make_value_estimator(ValueEstimators.TD0, gamma=0.95)
        >>> updater = SoftUpdate(loss, tau=0.01)
        >>> data = TensorDict(
        ...     {
        ...         "agents": {
        ...             "observation": torch.randn(*batch, n_agents, n_obs),
        ...             "action": torch.rand(*batch, n_agents, n_act) * 2 - 1,
        ...         },
        ...         "next": {
        ...             "agents": {
        ...                 "observation": torch.randn(*batch, n_agents, n_obs),
        ...                 "reward": torch.randn(*batch, n_agents, 1),
        ...             },
        ...             "done": torch.zeros(*batch, 1, dtype=torch.bool),
        ...             "terminated": torch.zeros(*batch, 1, dtype=torch.bool),
        ...         },
        ...     },
        ...     batch_size=batch,
        ... )
        >>> out = loss(data)
        >>> sorted(out.keys())  # doctest: +NORMALIZE_WHITESPACE
        ['loss_actor', 'loss_value', 'pred_value', 'pred_value_max', 'target_value',
         'target_value_max', 'td_error']
        >>> (out["loss_actor"] + out["loss_value"]).backward()
        >>> updater.step()
    """

    @dataclass
    class _AcceptedKeys:
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using
        ``.set_keys(key_name=key_value)`` and their default values. The
        ``("agents", ...)`` defaults follow the ``group`` argument of the loss.

        Attributes:
            action (NestedKey): the action written by the actor and stored in the
                replay batch, ``[*, N, A]``. Defaults to ``("agents", "action")``.
            action_preact (NestedKey): the actor's pre-tanh output, read by the
                policy regularizer. Defaults to ``("agents", "action_preact")``.
            state_action_value (NestedKey): the critic's output ``[*, N, 1]``.
                Defaults to ``("agents", "state_action_value")``.
            reward (NestedKey): the per-agent reward ``[*, N, 1]`` (under ``"next"``).
                Defaults to ``("agents", "reward")``.
            done (NestedKey): the done flag (under ``"next"``); when missing, the
                root ``"done"`` is expanded to it. Defaults to ``("agents", "done")``.
            terminated (NestedKey): the terminated flag (under ``"next"``); when
                missing, the root ``"terminated"`` is expanded to it.
                Defaults to ``("agents", "terminated")``.
            priority (NestedKey): where the per-sample squared TD error is written
                for a prioritized replay buffer. Defaults to ``"td_error"``.
            priority_weight (NestedKey): the importance weights of a prioritized
                replay buffer. Defaults to ``"priority_weight"``.
        """

        action: NestedKey = ("agents", "action")
        action_preact: NestedKey = ("agents", "action_preact")
        state_action_value: NestedKey = ("agents", "state_action_value")
        reward: NestedKey = ("agents", "reward")
        done: NestedKey = ("agents", "done")
        terminated: NestedKey = ("agents", "terminated")
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator: ValueEstimators = ValueEstimators.TD0
    out_keys = [
        "loss_actor",
        "loss_value",
        "pred_value",
        "target_value",
        "pred_value_max",
        "target_value_max",
        "td_error",
    ]
    SUPPORTED_VALUE_ESTIMATORS = (
        ValueEstimators.TD0,
        ValueEstimators.TD1,
        ValueEstimators.TDLambda,
    )

    actor_network: TensorDictModuleBase
    value_network: TensorDictModuleBase
    actor_network_params: TensorDictParams
    value_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    # The underscored LossModule members used below (_make_meta_params, _clear_weakrefs,
    # _maybe_get_priority_weight, _reduce_loss, _prepare_value_estimator_kwargs,
    # _value_estimator, _tensor_keys, _forward_value_estimator_keys) are the base class's
    # interface to its subclasses, called the same way by TorchRL's own DDPGLoss
    # (torchrl/objectives/ddpg.py); TorchRL has no public equivalent for a new loss.
    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        value_network: TensorDictModuleBase,
        *,
        group: str = "agents",
        others_actions: str = "batch",
        substitution: str = "auto",
        loss_function: str = "l2",
        policy_reg_coef: float = 0.0,
        delay_actor: bool = True,
        delay_value: bool = True,
        reduction: str | None = None,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        if others_actions not in OTHERS_ACTIONS:
            raise ValueError(
                f"others_actions must be one of {OTHERS_ACTIONS}, got {others_actions!r}."
            )
        if substitution not in _SUBSTITUTIONS:
            raise ValueError(f"substitution must be one of {_SUBSTITUTIONS}, got {substitution!r}.")
        self._in_keys = None
        super().__init__()
        self.others_actions = others_actions
        self.substitution = substitution
        self.loss_function = loss_function
        self.reduction = "mean" if reduction is None else reduction
        self.use_prioritized_weights = use_prioritized_weights
        self.delay_actor = delay_actor
        self.delay_value = delay_value
        self.policy_reg_coef = float(policy_reg_coef)

        actor_critic = ActorCriticWrapper(actor_network, value_network)
        params = TensorDict.from_module(actor_critic)
        params_meta = params.apply(
            self._make_meta_params, device=torch.device("meta"), filter_empty=False
        )
        with params_meta.to_module(actor_critic, preserve_module_state=False):
            self.__dict__["actor_critic"] = deepcopy(actor_critic)
        self.convert_to_functional(
            actor_network, "actor_network", create_target_params=self.delay_actor
        )
        self.convert_to_functional(
            value_network, "value_network", create_target_params=self.delay_value
        )
        self.actor_critic.module[0] = self.actor_network
        self.actor_critic.module[1] = self.value_network
        self._bind_networks()

        self.set_keys(
            action=(group, "action"),
            action_preact=(group, "action_preact"),
            state_action_value=(group, "state_action_value"),
            reward=(group, "reward"),
            done=(group, "done"),
            terminated=(group, "terminated"),
        )

    def _bind_networks(self) -> None:
        """Gives every network the parameters it is evaluated with, once, instead of per call.

        The online actor and critic hold ``actor_network_params`` and
        ``value_network_params`` themselves. Three copies hold the other parameter
        sets as tensors sharing their storage, with gradients off: the critic with
        detached parameters (the actor loss must not reach the critic), and the
        target actor and critic. Optimisers, :class:`~torchrl.objectives.SoftUpdate`
        and ``load_state_dict`` update parameters in place, so the copies follow;
        moving the loss (``.to(device)``) binds them again.
        """
        self.actor_network_params.to_module(self.actor_network)
        self.value_network_params.to_module(self.value_network)
        # Read from ``_modules``: the ``target_*_params`` attribute warns that no target
        # updater is associated yet, which is only ever true while the loss is built.
        # Without a delayed copy the target is the online network, detached.
        target_params = {}
        for name in ("actor_network", "value_network"):
            target = self._modules.get(f"target_{name}_params")
            target_params[name] = getattr(self, f"{name}_params").data if target is None else target
        bound = {
            "_detached_value_network": (self.value_network, self.value_network_params.detach()),
            "_target_actor_network": (self.actor_network, target_params["actor_network"]),
            "_target_value_network": (self.value_network, target_params["value_network"]),
        }
        for name, (network, params) in bound.items():
            copy = self.__dict__.get(name)
            if copy is None:
                copy = deepcopy(network)
                self.__dict__[name] = copy
            params.to_module(copy)
            copy.requires_grad_(False)

    def _apply(self, *args, **kwargs):
        out = super()._apply(*args, **kwargs)
        self._bind_networks()
        return out

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                value=self._tensor_keys.state_action_value,
                reward=self._tensor_keys.reward,
                done=self._tensor_keys.done,
                terminated=self._tensor_keys.terminated,
            )
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        network_keys = [*self.actor_network.in_keys, *self.value_network.in_keys]
        in_keys = {
            unravel_key(self.tensor_keys.action),
            unravel_key(("next", self.tensor_keys.reward)),
            unravel_key(("next", self.tensor_keys.done)),
            unravel_key(("next", self.tensor_keys.terminated)),
            *network_keys,
            *[unravel_key(("next", key)) for key in network_keys],
        }
        in_keys.discard(unravel_key(("next", self.tensor_keys.action)))
        if self.use_prioritized_weights:
            in_keys.add(unravel_key(self.tensor_keys.priority_weight))
        self._in_keys = sorted(in_keys, key=str)

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the critic and actor losses on a minibatch from the replay buffer.

        Also writes the per-sample squared TD error (averaged over the agents) to
        the ``priority`` key of ``tensordict`` for prioritized replay buffers.

        Args:
            tensordict (TensorDictBase): a batch of transitions with the in_keys of
                the actor and critic, at the root and under ``"next"``, the action,
                and the ``("next", ...)`` reward, done and terminated entries.

        Returns:
            a TensorDict with ``"loss_actor"``, ``"loss_value"`` and the scalar
            diagnostics ``"pred_value"``, ``"target_value"`` (means),
            ``"pred_value_max"``, ``"target_value_max"`` and ``"td_error"`` (mean
            squared TD error).
        """
        index = self._find_neighbours(tensordict)  # [*, N, k] or None, once for x
        next_index = self._find_neighbours(tensordict.get("next"))  # once for x'
        loss_value, metadata = self._loss_value(tensordict, index, next_index)
        loss_actor, metadata_actor = self._loss_actor(tensordict, index)
        metadata.update(metadata_actor)
        td_out = TensorDict(
            {"loss_actor": loss_actor, "loss_value": loss_value, **metadata}, batch_size=[]
        )
        self._clear_weakrefs(
            tensordict,
            td_out,
            "value_network_params",
            "target_value_network_params",
            "target_actor_network_params",
            "actor_network_params",
        )
        return td_out

    def _find_neighbours(self, state: TensorDictBase) -> torch.Tensor | None:
        """The critic's neighbour index ``[*, N, k]`` of the positions in ``state``: one search.

        ``None`` for a critic that has no ``find_neighbours`` (it then needs none).
        """
        find = getattr(self.value_network, "find_neighbours", None)
        return None if find is None else find(state)

    def _with_neighbours(self, state: TensorDictBase, index: torch.Tensor | None) -> TensorDictBase:
        """``state`` (a copy owned by the loss) with the neighbour index the critic reads."""
        if index is not None:
            state.set(self.value_network.neighbour_index_key, index)
        return state

    def _critic_input_keys(self, critic: TensorDictModuleBase) -> list[NestedKey]:
        """The critic's ``in_keys`` and its optional neighbour index."""
        neighbour_index_key = getattr(critic, "neighbour_index_key", None)
        return [*critic.in_keys, *([neighbour_index_key] if neighbour_index_key else [])]

    def _reduce(self, loss: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        weights = self._maybe_get_priority_weight(tensordict)
        if weights is not None:
            weights = expand_right(weights.reshape(loss.shape[: weights.ndim]), loss.shape)
        return self._reduce_loss(loss, tensordict=tensordict, weights=weights)

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        r"""The policy loss :math:`-Q_i(x, a_1, \ldots, \mu_i(o_i), \ldots, a_N)` (+ regularizer).

        Args:
            tensordict (TensorDictBase): the replay batch.

        Returns:
            the reduced loss and an (empty) dict of diagnostics.
        """
        return self._loss_actor(tensordict, self._find_neighbours(tensordict))

    def _loss_actor(
        self, tensordict: TensorDictBase, index: torch.Tensor | None
    ) -> tuple[torch.Tensor, dict]:
        """:meth:`loss_actor` with the critic's neighbour index of x (``None``: none needed)."""
        action_key = self.tensor_keys.action
        value_key = self.tensor_keys.state_action_value
        td_copy = tensordict.select(
            *self.actor_network.in_keys, *self.value_network.in_keys, action_key, strict=False
        ).detach()
        td_copy = self._with_neighbours(td_copy, index)
        batch_action = td_copy.get(action_key)  # [*, N, A]
        td_copy = self.actor_network(td_copy)
        policy_action = td_copy.get(action_key)  # [*, N, A]

        if self.others_actions == "policy":
            value = self._detached_value_network(td_copy).get(value_key)  # [*, N, 1]
        else:
            value = self._substituted_value(td_copy, batch_action, policy_action)
        loss_actor = -value.squeeze(-1)  # [*, N]

        if self.policy_reg_coef != 0.0:
            preactivation = td_copy.get(self.tensor_keys.action_preact, None)
            if preactivation is None:
                raise KeyError(
                    f"policy_reg_coef > 0 needs the actor's pre-tanh output at "
                    f"{self.tensor_keys.action_preact!r}; build the actor with "
                    "make_actor(..., write_preactivation=True) or change the key with "
                    "loss.set_keys(action_preact=...)."
                )
            loss_actor = loss_actor + self.policy_reg_coef * preactivation.pow(2).mean(-1)

        loss_actor = self._reduce(loss_actor, tensordict)
        self._clear_weakrefs(
            tensordict,
            loss_actor,
            "value_network_params",
            "target_value_network_params",
            "target_actor_network_params",
            "actor_network_params",
        )
        return loss_actor, {}

    def _substituted_value(
        self,
        td_copy: TensorDictBase,
        batch_action: torch.Tensor,
        policy_action: torch.Tensor,
    ) -> torch.Tensor:
        """:math:`Q_i` of the joint action with agent i's policy action and the others' batch actions.

        The critic is evaluated with detached parameters: only the actors get gradients.
        """
        action_key = self.tensor_keys.action
        value_key = self.tensor_keys.state_action_value
        critic = self._detached_value_network
        own_action_key = getattr(critic, "own_action_key", None)
        td_critic = td_copy.select(*self._critic_input_keys(critic), strict=False)
        if self.substitution == "auto" and own_action_key is not None:
            td_critic.set(action_key, batch_action)
            td_critic.set(own_action_key, policy_action)
            return critic(td_critic).get(value_key)  # [*, N, 1]

        n_agents = batch_action.shape[-2]
        own_slot = torch.eye(n_agents, dtype=torch.bool, device=batch_action.device).unsqueeze(-1)
        # entry i along dim -3: agent i's policy action in slot i, the batch actions elsewhere
        joint_action = torch.where(
            own_slot, policy_action.unsqueeze(-3), batch_action.unsqueeze(-3)
        )  # [*, N, N, A]
        td_joint = td_critic.unsqueeze(-1).expand(*td_critic.batch_size, n_agents)
        td_joint = td_joint.exclude(action_key)
        td_joint.set(action_key, joint_action)
        value = critic(td_joint).get(value_key)  # [*, N, N, 1]
        return value.diagonal(dim1=-3, dim2=-2).transpose(-1, -2)  # [*, N, 1]

    def _estimator_input(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The entries the value estimator reads, with done/terminated per agent."""
        reward_key = unravel_key(("next", self.tensor_keys.reward))
        keys = {
            reward_key,
            *[unravel_key(("next", key)) for key in self.actor_critic.in_keys],
        }
        td = tensordict.select(*keys, strict=False)
        reward = td.get(reward_key)  # [*, N, 1]
        for name in ("done", "terminated"):
            key = unravel_key(("next", getattr(self.tensor_keys, name)))
            flag = tensordict.get(key, None)
            if flag is None:
                flag = tensordict.get(("next", name), None)
            if flag is None and name == "terminated":
                flag = td.get(unravel_key(("next", self.tensor_keys.done)))
            if flag is None:
                raise KeyError(f"Found neither {key} nor ('next', {name!r}) in the tensordict.")
            if flag.shape != reward.shape:
                # a root flag [*, 1]: the same for every agent
                flag = flag.reshape(*flag.shape[:-1], *((1,) * (reward.ndim - flag.ndim)), 1)
                flag = flag.expand(reward.shape)
            td.set(key, flag)
        return td

    def value_target(self, tensordict: TensorDictBase) -> torch.Tensor:
        r"""The critic target :math:`y_i = r_i + \gamma (1 - d) Q'_i(x', \mu'(o'))`, ``[*, N, 1]``.

        Args:
            tensordict (TensorDictBase): the replay batch.
        """
        return self._value_target(tensordict, self._find_neighbours(tensordict.get("next")))

    def _value_target(
        self, tensordict: TensorDictBase, next_index: torch.Tensor | None
    ) -> torch.Tensor:
        """:meth:`value_target` with the critic's neighbour index of x' (``None``: none needed)."""
        td = self._estimator_input(tensordict)
        network_keys = {*self.actor_network.in_keys, *self.value_network.in_keys}
        next_td = tensordict.get("next").select(*network_keys, strict=False)
        next_td = self._with_neighbours(next_td, next_index)
        with torch.no_grad():
            next_td = self._target_value_network(self._target_actor_network(next_td))
        next_value = next_td.get(self.tensor_keys.state_action_value)  # [*, N, 1]
        return self.value_estimator.value_estimate(td, next_value=next_value).detach()

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        r"""The critic loss :math:`(Q_i(x, a) - y_i)^2` and its diagnostics.

        Args:
            tensordict (TensorDictBase): the replay batch.

        Returns:
            the reduced loss and a dict of scalar diagnostics.
        """
        index = self._find_neighbours(tensordict)
        next_index = self._find_neighbours(tensordict.get("next"))
        return self._loss_value(tensordict, index, next_index)

    def _loss_value(
        self,
        tensordict: TensorDictBase,
        index: torch.Tensor | None,
        next_index: torch.Tensor | None,
    ) -> tuple[torch.Tensor, dict]:
        """:meth:`loss_value` with the critic's neighbour indices of x and x'."""
        td_copy = tensordict.select(*self.value_network.in_keys, strict=False).detach()
        self.value_network(self._with_neighbours(td_copy, index))
        pred_value = td_copy.get(self.tensor_keys.state_action_value).squeeze(-1)  # [*, N]
        target_value = self._value_target(tensordict, next_index).squeeze(-1)  # [*, N]
        loss_value = distance_loss(pred_value, target_value, loss_function=self.loss_function)

        td_error = (pred_value - target_value).pow(2).detach()  # [*, N]
        priority = td_error.mean(-1)  # [*]
        if tensordict.device is not None:
            priority = priority.to(tensordict.device)
        tensordict.set(self.tensor_keys.priority, priority, inplace=True)
        with torch.no_grad():
            metadata = {
                "pred_value": pred_value.mean(),
                "target_value": target_value.mean(),
                "pred_value_max": pred_value.max(),
                "target_value_max": target_value.max(),
                "td_error": td_error.mean(),
            }
        loss_value = self._reduce(loss_value, tensordict)
        self._clear_weakrefs(
            tensordict,
            "value_network_params",
            "target_value_network_params",
            "target_actor_network_params",
            "actor_network_params",
        )
        return loss_value, metadata

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Sets the value estimator of the critic target (TD(0) by default).

        Args:
            value_type (ValueEstimators, optional): ``TD0``, ``TD1`` or ``TDLambda``.
            **hyperparams: e.g. ``gamma=0.95``.
        """
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={
                "value": self.tensor_keys.state_action_value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            value_network=self.actor_critic,
            **hp,
        )
