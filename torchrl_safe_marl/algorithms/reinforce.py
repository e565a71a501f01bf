r"""REINFORCE with a state-value baseline, each agent on its own observation and reward.

On-policy: every round the collector gathers ``collector.frames_per_batch`` frames
of whole episodes with the stochastic policy, and one gradient step is taken on
them (the batch is then discarded). TorchRL's
:class:`~torchrl.objectives.ReinforceLoss`,

.. math::
    L_\pi = -\,\mathbb{E}\big[\log \pi_\theta(a_{i,t} \mid o_{i,t})\, \hat A_{i,t}\big],
    \qquad L_V = \mathbb{E}\,\ell\big(V_\phi(o_{i,t}),\, \hat G_{i,t}\big),

with advantages :math:`\hat A` from TorchRL's GAE(γ, λ) estimator (``cfg.algo.gamma``,
``cfg.algo.lmbda``; λ = 1 gives the discounted return minus the baseline,
bootstrapped from :math:`V_\phi` where an episode is truncated), normalised over the
batch when ``cfg.algo.normalize_advantage`` is set. The advantages use a detached
baseline, so each loss reaches only its own network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from omegaconf import MISSING, DictConfig
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TruncatedNormal, ValueOperator
from torchrl.objectives import ReinforceLoss, ValueEstimators

from torchrl_safe_marl.algorithms.common import Algorithm
from torchrl_safe_marl.algorithms.config import AlgoConfig, within
from torchrl_safe_marl.envs.groups import Agents
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.modules import action_bounds_from_spec


@dataclass
class ReinforceConfig(AlgoConfig):
    """``conf/algo/reinforce.yaml``: on-policy, with a baseline."""

    lmbda: float = within(0, 1)
    normalize_advantage: bool = MISSING
    loss_critic_type: str = MISSING
    init_scale: float = MISSING


class Reinforce(Algorithm):
    """REINFORCE (see the module docstring); its policy is its own exploration."""

    on_policy = True
    config_class = ReinforceConfig

    @classmethod
    def validate(cls, cfg: DictConfig) -> None:
        """An own-observation baseline, the policy's own sampling, no warm-up, no layer."""
        name = cfg.algo.name
        if cfg.critic.kind != "independent":
            raise ConfigError(
                f"algo={name} learns a state-value baseline on each agent's own observation "
                f"and needs critic=independent, got critic={cfg.critic.kind}"
            )
        if cfg.exploration.kind != "none":
            raise ConfigError(
                f"algo={name} explores by sampling its stochastic policy and needs "
                f"exploration=none, got exploration={cfg.exploration.kind}"
            )
        if cfg.safety.enabled:
            raise ConfigError(f"algo={name} does not support the safety layer: use safety=off")
        if cfg.collector.init_random_frames:
            raise ConfigError(
                f"algo={name} learns on-policy from its own actions only and needs "
                f"collector.init_random_frames=0, got {cfg.collector.init_random_frames}"
            )

    def __init__(
        self, cfg: DictConfig, env: EnvBase, safety: TensorDictModuleBase | None = None
    ) -> None:
        super().__init__(cfg, env, safety)
        self.actor = stochastic_actor(cfg, env, self.agents.group, self.agents.observation_dim)
        self.collection_policy = self.evaluation_policy = self.actor
        group = self.agents.group
        baseline = ValueOperator(
            MultiAgentMLP(
                self.agents.observation_dim,
                1,
                self.agents.n_agents,
                centralized=False,
                share_params=cfg.critic.share_params,
                num_cells=list(cfg.critic.num_cells),
                device=cfg.device,
            ),
            in_keys=[(group, "observation")],
            out_keys=[(group, "state_value")],
        )
        self.loss = ReinforceLoss(self.actor, baseline, loss_critic_type=cfg.algo.loss_critic_type)
        self.loss.set_keys(
            action=(group, "action"),
            reward=(group, "reward"),
            done=(group, "done"),
            terminated=(group, "terminated"),
            value=(group, "state_value"),
            advantage=(group, "advantage"),
            value_target=(group, "value_target"),
        )
        self.loss.make_value_estimator(
            ValueEstimators.GAE,
            gamma=cfg.algo.gamma,
            lmbda=cfg.algo.lmbda,
            average_gae=cfg.algo.normalize_advantage,
        )
        self.target_updater = None
        self.optimizers = {
            "actor": torch.optim.Adam(
                self.loss.actor_network_params.values(True, True), lr=cfg.algo.lr_actor
            ),
            "critic": torch.optim.Adam(
                self.loss.critic_network_params.values(True, True), lr=cfg.algo.lr_critic
            ),
        }

    @classmethod
    def replay_keys(cls, groups: dict[str, Agents]) -> list:
        return []  # nothing is stored: the update reads the whole collected batch

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        return batch

    def round_stats(self, batch: TensorDictBase) -> dict[str, float]:
        return {"sigma": batch.get((self.agents.group, "scale")).mean().item()}


def stochastic_actor(
    cfg: DictConfig, env: EnvBase, group: str, observation_dim: int
) -> ProbabilisticActor:
    r"""The policy :math:`\pi_\theta(a_i \mid o_i)`, each agent on its own observation.

    A :class:`~torchrl.modules.MultiAgentMLP` (``cfg.algo.num_cells``,
    ``cfg.algo.share_params``) gives the location :math:`\mu_\theta(o_i)`; the scale
    :math:`\sigma` is a learned state-independent parameter per action dimension
    (starting at ``cfg.algo.init_scale``), and the action is drawn from a normal
    truncated to the action box (TorchRL's :class:`~torchrl.modules.TruncatedNormal`):

    .. math::
        \pi_\theta(a_i \mid o_i) \propto
        \mathcal{N}\big(a_i;\, \tanh \mu_\theta(o_i),\, \sigma^2\big),
        \qquad a_i \in [-1, 1]^A.

    Its log-probabilities stay bounded at the edges of the box, where a tanh-squashed
    normal's diverge. The deterministic action of evaluation is the distribution's mean.
    """
    action_spec = env.full_action_spec[group, "action"]
    action_dim = action_spec.shape[-1]
    network = MultiAgentMLP(
        observation_dim,
        action_dim,
        action_spec.shape[-2],
        centralized=False,
        share_params=cfg.algo.share_params,
        num_cells=list(cfg.algo.num_cells),
        device=cfg.device,
    )
    low, high = action_bounds_from_spec(action_spec)
    return ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(
                network,
                AddStateIndependentNormalScale(
                    action_dim,
                    scale_mapping="exp",
                    init_value=math.log(cfg.algo.init_scale),
                    device=cfg.device,
                ),
            ),
            in_keys=[(group, "observation")],
            out_keys=[(group, "loc"), (group, "scale")],
        ),
        in_keys=[(group, "loc"), (group, "scale")],
        out_keys=[(group, "action")],
        distribution_class=TruncatedNormal,
        distribution_kwargs={
            "low": low.to(cfg.device),
            "high": high.to(cfg.device),
            "tanh_loc": True,
            "upscale": 1.0,
        },
    )
