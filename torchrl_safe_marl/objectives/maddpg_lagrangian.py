"""MADDPG with a cost critic and a Lagrange multiplier: the Lagrangian baseline of safe RL.

The constrained problem ``max J_r(π)  s.t.  J_c(π) ≤ d`` (a CMDP, the cost being a
per-step signal such as the collisions an agent is in) is relaxed to
``J_r(π) − λ (J_c(π) − d)``. Beside MADDPG's reward critic Q_i a cost critic
Q^c_i(x, a) learns the discounted cost return with the same TD(0) target
(``y^c_i = c_i + γ (1 − d) Q^c′_i(x′, μ′(o′))``), and every actor minimises

    L(θ_i) = (−Q_i(x, …, μ_i(o_i), …) + λ Q^c_i(x, …, μ_i(o_i), …)) / (1 + λ),

the scaling by 1 + λ keeping the step size of the actor bounded as λ grows (as in
OmniSafe's DDPG-Lag). λ itself is not learned by gradient: the algorithm updates it
from measured cost returns (:class:`~.LagrangeMultiplier`). The actors run once a
minibatch: both critics' actor terms read the same actions.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators

from torchrl_safe_marl.objectives.lagrange_multiplier import LagrangeMultiplier
from torchrl_safe_marl.objectives.maddpg import MADDPGLoss

__all__ = ["MADDPGLagrangianLoss"]


class MADDPGLagrangianLoss(LossModule):
    """Reward and cost MADDPG losses on one actor, combined by the multiplier λ.

    Args:
        actor_network: the deterministic actors (shared by both losses).
        value_network: the reward critic.
        cost_value_network: the cost critic (same inputs and output key as the reward
            critic; a second instance of the same kind).
        multiplier: the Lagrange multiplier λ (its current value is read at each call).

    Keyword Args:
        group: the agents' group.
        cost_key: the per-agent cost the cost critic learns, read under ``"next"``
            (``(group, "cost")`` by default).
        **kwargs: further :class:`~.MADDPGLoss` arguments (``others_actions``,
            ``policy_reg_coef`` — the regularizer enters the reward part only).

    The output holds ``loss_actor``, ``loss_value`` (reward critic),
    ``loss_cost_value`` (cost critic), the reward critic's diagnostics, ``pred_cost``
    (mean Q^c) and ``lagrange_multiplier``.

    Examples:
        >>> from torchrl_safe_marl.modules import make_actor, make_critic
        >>> actor = make_actor(6, 2, 3)
        >>> loss = MADDPGLagrangianLoss(
        ...     actor,
        ...     make_critic("centralized", 6, 2, 3),
        ...     make_critic("centralized", 6, 2, 3),
        ...     LagrangeMultiplier(cost_limit=1.0),
        ... )
        >>> sorted(key for key in loss.in_keys if key[0] == "next")[0]
        ('next', 'agents', 'cost')
    """

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        value_network: TensorDictModuleBase,
        cost_value_network: TensorDictModuleBase,
        multiplier: LagrangeMultiplier,
        *,
        group: str = "agents",
        cost_key: tuple[str, ...] | None = None,
        **kwargs,
    ) -> None:
        super().__init__()
        self.reward_loss = MADDPGLoss(actor_network, value_network, group=group, **kwargs)
        cost_kwargs = {**kwargs, "policy_reg_coef": 0.0}
        self.cost_loss = MADDPGLoss(actor_network, cost_value_network, group=group, **cost_kwargs)
        self.cost_loss.set_keys(reward=cost_key or (group, "cost"))
        self.multiplier = multiplier

    @property
    def actor_network_params(self):
        return self.reward_loss.actor_network_params

    @property
    def value_network_params(self):
        return self.reward_loss.value_network_params

    @property
    def cost_value_network_params(self):
        return self.cost_loss.value_network_params

    @property
    def in_keys(self) -> list:
        return sorted({*self.reward_loss.in_keys, *self.cost_loss.in_keys}, key=str)

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """The same value estimator (TD(0) by default) for the reward and the cost critic."""
        self.reward_loss.make_value_estimator(value_type, **hyperparams)
        self.cost_loss.make_value_estimator(value_type, **hyperparams)
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Both critics' TD losses and the Lagrangian actor loss on a replay minibatch."""
        reward, cost = self.reward_loss, self.cost_loss
        index = reward._find_neighbours(tensordict)
        next_index = reward._find_neighbours(tensordict.get("next"))
        loss_value, metadata = reward._loss_value(tensordict, index, next_index)
        loss_cost_value, cost_metadata = cost._loss_value(tensordict, index, next_index)
        loss_reward_actor, loss_cost_actor = self._actor_terms(tensordict, index)
        lagrange = float(self.multiplier.value)
        loss_actor = (loss_reward_actor - lagrange * loss_cost_actor) / (1.0 + lagrange)
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_value": loss_value,
                "loss_cost_value": loss_cost_value,
                **metadata,
                "pred_cost": cost_metadata["pred_value"],
                "lagrange_multiplier": self.multiplier.value.clone(),
            },
            batch_size=[],
        )

    def _actor_terms(
        self, tensordict: TensorDictBase, index: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``−Q`` (+ regularizer) and ``−Q^c`` of the actors' actions, reduced.

        What each :class:`~.MADDPGLoss`'s ``_loss_actor`` computes, with the actor run
        once for both: the two losses share the actor and its parameters, so its
        actions (and their gradient path) are the same for both critics.
        """
        reward, cost = self.reward_loss, self.cost_loss
        action_key = reward.tensor_keys.action
        td_copy = tensordict.select(
            *reward.actor_network.in_keys,
            *reward.value_network.in_keys,
            *cost.value_network.in_keys,
            action_key,
            strict=False,
        ).detach()
        batch_action = td_copy.get(action_key)  # [*, N, A]
        td_copy = reward.actor_network(td_copy)  # the one actor forward
        policy_action = td_copy.get(action_key)  # [*, N, A]
        terms = []
        for loss in (reward, cost):
            # each critic reads its own shallow copy, with its own neighbour index key
            td_loss = loss._with_neighbours(td_copy.copy(), index)
            value_key = loss.tensor_keys.state_action_value
            if loss.others_actions == "policy":
                value = loss._detached_value_network(td_loss).get(value_key)  # [*, N, 1]
            else:
                value = loss._substituted_value(td_loss, batch_action, policy_action)
            term = -value.squeeze(-1)  # [*, N]
            if loss.policy_reg_coef != 0.0:  # the reward loss's only
                preactivation = td_loss.get(loss.tensor_keys.action_preact, None)
                if preactivation is None:
                    raise KeyError(
                        f"policy_reg_coef > 0 needs the actor's pre-tanh output at "
                        f"{loss.tensor_keys.action_preact!r}; build the actor with "
                        "make_actor(..., write_preactivation=True) or change the key with "
                        "loss.set_keys(action_preact=...)."
                    )
                term = term + loss.policy_reg_coef * preactivation.pow(2).mean(-1)
            term = loss._reduce(term, tensordict)
            # LossModule's subclass hook, as MADDPGLoss's own actor loss calls it
            loss._clear_weakrefs(
                tensordict,
                term,
                "value_network_params",
                "target_value_network_params",
                "target_actor_network_params",
                "actor_network_params",
            )
            terms.append(term)
        return terms[0], terms[1]
