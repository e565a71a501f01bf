"""One gradient step of the actors and critics."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule, SoftUpdate


def gradient_step(
    loss: LossModule,
    optimizers: dict[str, torch.optim.Optimizer],
    target_updater: SoftUpdate | None,
    batch: TensorDictBase,
    max_grad_norm: float | None,
) -> dict[str, float]:
    """Minimise the sum of the loss's ``loss_*`` entries on ``batch`` (TorchRL's
    convention: ``loss_actor``, ``loss_value``, a Lagrangian's ``loss_cost_value``),
    then soft-update the targets (if any).

    Each loss must reach only its own networks (MADDPG's actor loss reads the critic
    through detached parameters, REINFORCE's advantages use a detached baseline);
    the networks of each optimiser are clipped to ``max_grad_norm`` separately.
    """
    losses = loss(batch)
    terms = {name: value for name, value in losses.items() if name.startswith("loss_")}
    for optimizer in optimizers.values():
        optimizer.zero_grad(set_to_none=True)
    sum(terms.values()).backward()
    grad_norms = {}
    for name, optimizer in optimizers.items():
        params = [p for group in optimizer.param_groups for p in group["params"]]
        if max_grad_norm is not None:
            grad_norms[f"grad_norm_{name}"] = torch.nn.utils.clip_grad_norm_(
                params, max_grad_norm
            ).item()
        optimizer.step()
    if target_updater is not None:
        target_updater.step()
    return {**{name: value.item() for name, value in terms.items()}, **grad_norms}
