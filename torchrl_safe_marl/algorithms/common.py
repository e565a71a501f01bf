"""What every algorithm of the app provides, so that one experiment runs them all.

An algorithm (BenchMARL's ``benchmarl/algorithms/common.py`` is the model) builds,
from the run's config and env, its policy for collection and for evaluation, its
loss, target updater and optimisers. It owns :meth:`Algorithm.process_batch`, what a
stored transition holds, and :meth:`Algorithm.update`, one gradient step;
:class:`~torchrl_safe_marl.training.experiment.Experiment` does the rest (collect,
store, evaluate, checkpoint) the same way for every algorithm.

Its config is a dataclass beside it (:attr:`Algorithm.config_class`, an
:class:`~torchrl_safe_marl.algorithms.config.AlgoConfig`), the schema of its
``conf/algo/<name>.yaml``; what its config must agree on with the other groups
(``critic``, ``exploration``, ``safety``, ``collector``) it checks in
:meth:`Algorithm.validate`. Both are read through the registry ``ALGORITHMS``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_safe_marl.algorithms.config import AlgoConfig
from torchrl_safe_marl.algorithms.update import gradient_step
from torchrl_safe_marl.envs.groups import Agents, groups_of
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.objectives import TargetUpdates


class Algorithm(ABC):
    """The networks, loss and optimisers of one algorithm on one env.

    Subclasses set :attr:`actor` (the policy network without exploration or safety
    layer), :attr:`collection_policy`, :attr:`evaluation_policy`, :attr:`loss`,
    :attr:`optimizers` and :attr:`target_updater` (or ``None``) in their constructor.

    Args:
        cfg (DictConfig): the run's config (``cfg.algo`` is this algorithm's).
        env (EnvBase): the training env; its specs size the networks.
        safety (TensorDictModuleBase, optional): the safety layer the policies act through (with
            several groups, a sequence of one layer per group).
    """

    on_policy: ClassVar[bool] = False  # True: the update consumes the collected batch itself
    several_groups: ClassVar[bool] = False  # True: it trains envs with several agent groups
    # the schema of ``cfg.algo`` (its YAML's keys and their checks); every subclass names one
    config_class: ClassVar[type[AlgoConfig]]

    actor: TensorDictModuleBase
    loss: LossModule
    optimizers: dict[str, torch.optim.Optimizer]
    target_updater: SoftUpdate | TargetUpdates | None
    collection_policy: TensorDictModuleBase
    evaluation_policy: TensorDictModuleBase

    def __init__(
        self, cfg: DictConfig, env: EnvBase, safety: TensorDictModuleBase | None = None
    ) -> None:
        self.cfg = cfg
        self.groups: dict[str, Agents] = groups_of(env)
        if len(self.groups) > 1 and not self.several_groups:
            raise ConfigError(
                f"algo={cfg.algo.name} trains one group of agents; env {cfg.env.scenario} has "
                f"the groups {list(self.groups)}: set env.group_map=all_in_one where their "
                "sizes agree, or use algo=maddpg"
            )
        self.safety = safety

    @classmethod
    def validate(cls, cfg: DictConfig) -> None:
        """Raise :class:`ConfigError`, naming the keys, where ``cfg``'s other groups do not
        suit this algorithm (called by :func:`torchrl_safe_marl.training.config.validate`
        once ``cfg.algo`` passed :attr:`config_class`'s checks); nothing by default."""
        return None

    @property
    def teams(self) -> dict[str, dict[str, slice]]:
        """Each group's teams (team → slice of the group's agents), what the metrics
        report each group's and each team's reward by."""
        return {group: agents.teams for group, agents in self.groups.items()}

    @property
    def agents(self) -> Agents:
        """The group of agents, for an algorithm of one group (the first group otherwise)."""
        return next(iter(self.groups.values()))

    @property
    def random_warmup(self) -> bool:
        """Whether the collector's uniformly random warm-up actions may be used.

        They bypass the policy, and so a safety layer in it: with a layer the warm-up
        frames are collected by the policy through the layer instead.
        """
        return self.safety is None

    @classmethod
    @abstractmethod
    def replay_keys(cls, groups: dict[str, Agents]) -> list:
        """The entries of a transition that :meth:`update` reads: what a stored frame holds
        (a class method, so that the replay storage is sized before anything is built)."""

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """The transitions of a collected ``[B, T]`` batch as the update reads them."""
        return batch.select(*self.replay_keys(self.groups))

    def update(self, data: TensorDictBase) -> dict[str, float]:
        """One gradient step on ``data`` (a replay sample, or the batch when on-policy)."""
        return gradient_step(
            self.loss, self.optimizers, self.target_updater, data, self.cfg.algo.max_grad_norm
        )

    def after_collection(self, batch: TensorDictBase) -> None:
        """Called once per collected ``[B, T]`` batch (noise annealing, a Lagrange
        multiplier's update from the episodes it ends); nothing by default."""
        return None

    def after_updates(self, buffer: ReplayBuffer | None) -> None:
        """Called after each round of gradient steps, with the replay buffer if any; nothing
        by default."""
        return None

    def round_stats(self, batch: TensorDictBase) -> dict[str, float]:
        """Scalars of the algorithm to log for one round (e.g. the exploration scale)."""
        return {}

    def target_actor_state(self, loss_state: dict[str, Any]) -> dict[str, torch.Tensor] | None:
        """The target actors' parameters in ``loss_state`` (a checkpoint's ``"loss"``),
        keyed as :attr:`actor`'s state dict; ``None`` for an algorithm without target
        actors (what ``evaluate actor=target`` loads)."""
        return None

    def state_dict(self) -> dict[str, Any]:
        """The networks, exploration state and optimisers, as a checkpoint stores them."""
        return {
            "loss": self.loss.state_dict(),
            "policy": self.collection_policy.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.loss.load_state_dict(state["loss"])
        self.collection_policy.load_state_dict(state["policy"])
        for name, optimizer in self.optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
