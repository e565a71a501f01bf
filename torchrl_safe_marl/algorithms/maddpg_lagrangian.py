"""MADDPG-Lagrangian: the constrained-MDP baseline a safety layer is compared against.

MADDPG with a cost critic per agent beside the reward critic, actors trained on
−Q + λ·Q^c (:class:`~torchrl_safe_marl.objectives.MADDPGLagrangianLoss`) and the
multiplier λ ≥ 0 moved after every collected batch toward the episode cost limit
``cfg.algo.cost_limit`` (:class:`~torchrl_safe_marl.objectives.LagrangeMultiplier`:
dual ascent, or the PID-Lagrangian of Stooke et al. 2020). The cost is the env's
per-agent ``(group, "cost")``; the cost return it constrains is the episode's total
cost over the group's agents, as the metrics report it (``cost_return``).

It composes with the rest: a safety layer (``safety=layer``) keeps the hard
constraints it can linearize while λ prices the remaining violations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule

from torchrl_safe_marl.algorithms.config import at_least, known, positive, within
from torchrl_safe_marl.algorithms.maddpg import MADDPG, MADDPGConfig, fused_adam
from torchrl_safe_marl.envs.groups import Agents
from torchrl_safe_marl.errors import config_section
from torchrl_safe_marl.objectives import (
    FusedSoftUpdate,
    LagrangeMultiplier,
    MADDPGLagrangianLoss,
    TargetUpdates,
)


@dataclass
class LagrangianConfig:
    """``algo.lagrangian`` of ``conf/algo/maddpg_lagrangian.yaml``: λ's update rule."""

    rule: str = known("torchrl_safe_marl.objectives:UPDATE_RULES")
    initial_value: float = at_least(0)
    lr: float = positive()
    kp: float = at_least(0)
    ki: float = at_least(0)
    kd: float = at_least(0)
    ema_alpha: float = within(0, 1)
    d_delay: int = positive(integer=True)
    max_value: float = positive()


@dataclass
class MADDPGLagrangianConfig(MADDPGConfig):
    """``conf/algo/maddpg_lagrangian.yaml``: MADDPG's keys, a cost limit and λ's rule."""

    cost_limit: float = at_least(0)
    lagrangian: LagrangianConfig = field(default_factory=LagrangianConfig)


class MADDPGLagrangian(MADDPG):
    """MADDPG under a cost constraint by Lagrangian relaxation (see the module docstring).

    Its config agrees with every other group as MADDPG's does (:meth:`MADDPG.validate`).
    """

    several_groups = False
    config_class = MADDPGLagrangianConfig

    def build_loss(self, cfg: DictConfig, env: EnvBase) -> LossModule:
        with config_section("algo.lagrangian"):
            self.multiplier = LagrangeMultiplier(
                cost_limit=cfg.algo.cost_limit, **cfg.algo.lagrangian
            )
        return MADDPGLagrangianLoss(
            self.actor,
            self.build_critic(cfg, env),
            self.build_critic(cfg, env),
            self.multiplier,
            group=self.agents.group,
            others_actions=cfg.algo.others_actions,
            policy_reg_coef=cfg.algo.policy_reg_coef,
        )

    def build_target_updater(self, cfg: DictConfig) -> TargetUpdates:
        return TargetUpdates(
            FusedSoftUpdate(self.loss.reward_loss, tau=cfg.algo.tau),
            FusedSoftUpdate(self.loss.cost_loss, tau=cfg.algo.tau),
        )

    def build_optimizers(self, cfg: DictConfig) -> dict[str, torch.optim.Optimizer]:
        return {
            **super().build_optimizers(cfg),
            "cost_critic": fused_adam(self.loss.cost_value_network_params, cfg.algo.lr_critic),
        }

    @classmethod
    def replay_keys(cls, groups: dict[str, Agents]) -> list:
        """MADDPG's keys and the per-agent cost of the transition."""
        return [*super().replay_keys(groups), *(("next", group, "cost") for group in groups)]

    def after_collection(self, batch: TensorDictBase) -> None:
        """Anneal the noise, and move λ by the mean cost return of the episodes that ended."""
        super().after_collection(batch)
        done = batch.get(("next", "done")).squeeze(-1)  # [B, T]
        if done.any():
            episode_cost = batch.get(("next", self.agents.group, "episode_cost"))[done]
            self.multiplier.update(episode_cost.sum((-2, -1)).mean().item())

    def round_stats(self, batch: TensorDictBase) -> dict[str, float]:
        return {**super().round_stats(batch), "lagrange_multiplier": float(self.multiplier.value)}
