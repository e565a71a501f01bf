r"""TorchRL's :class:`~torchrl.objectives.SoftUpdate` with all leaves of a network updated in one call."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase, is_tensor_collection
from torchrl.objectives import SoftUpdate

__all__ = ["FusedSoftUpdate", "TargetUpdates"]


class FusedSoftUpdate(SoftUpdate):
    r"""Polyak averaging of the target networks, :math:`\theta' \leftarrow (1 - \tau)\theta' + \tau\theta`.

    The same update as :class:`~torchrl.objectives.SoftUpdate` (same arguments,
    initialisation and state dict), but each network's parameters are lerped with one
    :func:`torch._foreach_lerp_` call instead of through ``TensorDict.data``, which
    rebuilds a tensordict of every network at every step, a cost that is a sizeable
    share of a gradient step for the small networks of particle tasks.

    Examples:
        >>> from torchrl_safe_marl.modules import make_actor, make_critic
        >>> from torchrl_safe_marl.objectives import MADDPGLoss
        >>> loss = MADDPGLoss(make_actor(6, 2, 3), make_critic("centralized", 6, 2, 3))
        >>> updater = FusedSoftUpdate(loss, tau=0.01)
        >>> updater.step()
    """

    # SoftUpdate._step is the per-parameter update TorchRL's SoftUpdate and HardUpdate
    # each define for TargetNetUpdater.step to call: the override point, not private state.
    @torch.no_grad()
    def _step(
        self, p_source: torch.Tensor | TensorDictBase, p_target: torch.Tensor | TensorDictBase
    ) -> None:
        if not is_tensor_collection(p_source):
            super()._step(p_source, p_target)
            return
        keys = list(p_source.keys(True, True))
        sources = [p_source.get(key).detach() for key in keys]
        targets = [p_target.get(key) for key in keys]
        floating = [i for i, target in enumerate(targets) if target.is_floating_point()]
        # torch's fused multi-tensor lerp (what torch.optim's foreach paths use): one
        # kernel for all parameters; torch exposes it only under this name
        torch._foreach_lerp_(
            [targets[i] for i in floating], [sources[i] for i in floating], 1.0 - self.eps
        )


class TargetUpdates:
    """Several target updaters stepped as one, for a loss made of several losses
    (MADDPG-Lagrangian's reward and cost losses each have their targets).

    Args:
        *updaters: the updaters, stepped in order.
    """

    def __init__(self, *updaters: SoftUpdate) -> None:
        self.updaters = updaters

    def step(self) -> None:
        for updater in self.updaters:
            updater.step()
