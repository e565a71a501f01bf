r"""MADDPG over several groups of agents (Lowe et al. 2017 with heterogeneous agents).

Speaker and listener, adversaries and good agents: groups whose observations and
actions differ, cooperative or competitive, trained together. Each group ``g`` has
its actors and critics and its own :class:`~.MADDPGLoss`; the centralized critic of
every agent sees the observations and actions of all groups (a critic built with
``context_groups``), so the target of group ``g``,

.. math::
    y^g_i = r^g_i + \gamma (1 - d)\, Q'^g_i\big(x', \mu'^{1}(o'^{1}), \ldots, \mu'^{G}(o'^{G})\big),

needs the next actions of every group's target actors. This loss computes them once
per minibatch and hands them to each group's loss. In group ``g``'s actor loss only
its own agents' actions are replaced by its policy; the other groups' actions are the
replay batch's, so no group's actor gradient reaches another group's parameters.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators

from torchrl_safe_marl.objectives.maddpg import MADDPGLoss

__all__ = ["MultiGroupMADDPGLoss"]


class MultiGroupMADDPGLoss(LossModule):
    """One :class:`~.MADDPGLoss` per group, with the target next actions of all groups.

    Args:
        losses: group → that group's loss (its actor writes ``(group, "action")``,
            its critic reads every group's observation and action).

    The output holds ``loss_actor_<group>`` and ``loss_value_<group>`` for every
    group (what :func:`~torchrl_safe_marl.algorithms.update.gradient_step` sums), and
    each group's ``pred_value_<group>`` and ``td_error_<group>``.

    Examples:
        >>> from torchrl_safe_marl.modules import make_actor, make_critic
        >>> losses = {
        ...     "speaker": MADDPGLoss(
        ...         make_actor(3, 3, 1, group="speaker"),
        ...         make_critic("centralized", 3, 3, 1, group="speaker",
        ...                     context_groups={"listener": (1, 11, 2)}),
        ...         group="speaker",
        ...     ),
        ...     "listener": MADDPGLoss(
        ...         make_actor(11, 2, 1, group="listener"),
        ...         make_critic("centralized", 11, 2, 1, group="listener",
        ...                     context_groups={"speaker": (1, 3, 3)}),
        ...         group="listener",
        ...     ),
        ... }
        >>> loss = MultiGroupMADDPGLoss(losses)
        >>> ("next", "speaker", "reward") in loss.in_keys
        True
    """

    def __init__(self, losses: dict[str, MADDPGLoss]) -> None:
        super().__init__()
        if not losses:
            raise ValueError("MultiGroupMADDPGLoss needs the loss of at least one group")
        self.group_losses = torch.nn.ModuleDict(losses)

    @property
    def in_keys(self) -> list:
        """What a replay batch must hold: every group's loss's entries but the next
        actions, which this loss computes."""
        computed = {("next", group, "action") for group in self.group_losses}
        keys = {key for loss in self.group_losses.values() for key in loss.in_keys}
        return sorted(keys - computed, key=str)

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """The same value estimator (TD(0) by default) for every group's critic."""
        for loss in self.group_losses.values():
            loss.make_value_estimator(value_type, **hyperparams)
        return self

    @torch.no_grad()
    def target_next_actions(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict`` (a shallow copy) with every group's target action
        :math:`\\mu'^g(o'^g)` under ``("next", group, "action")``."""
        tensordict = tensordict.clone(False)
        nxt = tensordict.get("next")
        for group, loss in self.group_losses.items():
            inputs = nxt.select(*loss.actor_network.in_keys, strict=False)
            action = loss._target_actor_network(inputs).get((group, "action"))
            nxt.set((group, "action"), action)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Every group's critic and actor losses on a replay minibatch."""
        batch = self.target_next_actions(tensordict)
        out = {}
        for group, loss in self.group_losses.items():
            losses = loss(batch)
            out[f"loss_actor_{group}"] = losses["loss_actor"]
            out[f"loss_value_{group}"] = losses["loss_value"]
            out[f"pred_value_{group}"] = losses["pred_value"]
            out[f"td_error_{group}"] = losses["td_error"]
        return TensorDict(out, batch_size=[])
