"""TensorDict modules: actors, critics and exploration."""

from torchrl_safe_marl.modules.actors import action_bounds_from_spec, make_actor
from torchrl_safe_marl.modules.agent_mlp import AgentLayerNorm, AgentLinear, AgentMLP
from torchrl_safe_marl.modules.critics import (
    CRITIC_KINDS,
    CentralizedCritic,
    IndependentCritic,
    KNNCritic,
    make_critic,
)
from torchrl_safe_marl.modules.exploration import (
    EXPLORATION_KINDS,
    AdaptiveParamNoise,
    ExplorationHooks,
    GaussianNoise,
    NoExploration,
    OrnsteinUhlenbeckNoise,
    exploration_class,
    make_exploration,
)

__all__ = [
    "CRITIC_KINDS",
    "EXPLORATION_KINDS",
    "AdaptiveParamNoise",
    "AgentLayerNorm",
    "AgentLinear",
    "AgentMLP",
    "CentralizedCritic",
    "ExplorationHooks",
    "GaussianNoise",
    "IndependentCritic",
    "KNNCritic",
    "NoExploration",
    "OrnsteinUhlenbeckNoise",
    "action_bounds_from_spec",
    "exploration_class",
    "make_actor",
    "make_critic",
    "make_exploration",
]
