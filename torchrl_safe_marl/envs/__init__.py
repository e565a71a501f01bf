"""The batched numpy particle world and its TorchRL and PettingZoo interfaces."""

from torchrl_safe_marl.envs.factory import make_env
from torchrl_safe_marl.envs.pettingzoo import ParticleParallelEnv, parallel_env
from torchrl_safe_marl.envs.scenarios import SCENARIOS, Scenario, make_scenario
from torchrl_safe_marl.envs.simulator import ParticleSimulator
from torchrl_safe_marl.envs.torchrl import ParticleEnv
from torchrl_safe_marl.envs.world import EntitySpec, World

__all__ = [
    "SCENARIOS",
    "EntitySpec",
    "ParticleEnv",
    "ParticleParallelEnv",
    "ParticleSimulator",
    "Scenario",
    "World",
    "make_env",
    "make_scenario",
    "parallel_env",
]
