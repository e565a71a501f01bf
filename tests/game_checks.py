"""What the mpe2 parity tests and the games' tests share: copying an mpe2 world into
ours, the cost check, and TorchRL's PettingZoo wrapper grouping the agents of our
PettingZoo adapter as our TorchRL env does."""

from __future__ import annotations

import torch
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv, ParticleSimulator, parallel_env


def copy_mpe2_state(reference, ours: ParticleSimulator) -> None:
    """Every entity's position and velocity (and the agents' communication state, where
    the world has one) of an mpe2 env's world, into world 0 of ``ours``."""
    world = reference.unwrapped.world
    for index, entity in enumerate(world.agents + world.landmarks):
        ours.world.pos[0, index] = entity.state.p_pos
        ours.world.vel[0, index] = entity.state.p_vel
    if ours.world.comm.shape[-1]:
        for index, agent in enumerate(world.agents):
            ours.world.comm[0, index] = agent.state.c
    ours.world.state_changed()


def assert_cost_is_collisions(env: ParticleEnv) -> None:
    """On a random rollout every group's cost is its collisions metric, some collisions
    happen, and the root cost is the sum over all agents."""
    torch.manual_seed(0)
    rollout = env.rollout(25, break_when_any_done=False)["next"]
    for group in env.group_map:
        torch.testing.assert_close(rollout[group, "cost"], rollout[group, "info", "collisions"])
    per_agent = torch.cat([rollout[group, "cost"] for group in env.group_map], dim=-2)
    assert per_agent.sum() > 0
    torch.testing.assert_close(rollout["cost"], per_agent.sum(dim=-2))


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
