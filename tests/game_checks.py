"""Checks every game of several groups shares: TorchRL's PettingZoo wrapper groups the
agents of our PettingZoo adapter as our TorchRL env does."""

from __future__ import annotations

import torch
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv, parallel_env


def assert_wrapper_groups_as_our_env(scenario: str, **kwargs) -> None:
    """``PettingZooWrapper`` over ``parallel_env(scenario)`` has our env's groups and
    observation sizes, and passes ``check_env_specs``."""
    wrapped = PettingZooWrapper(env=parallel_env(scenario, **kwargs))
    ours = ParticleEnv(scenario, num_envs=1, **kwargs)
    assert list(wrapped.group_map) == list(ours.group_map)
    check_env_specs(wrapped)
    torch.manual_seed(0)
    rollout = wrapped.rollout(10)
    for group in ours.group_map:
        assert (
            rollout[group, "observation"].shape[-1]
            == ours.observation_spec[group, "observation"].shape[-1]
        )
