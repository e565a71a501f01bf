"""The batched numpy particle world and its TorchRL and PettingZoo interfaces."""

from torchrl_safe_marl.envs.scenarios import SCENARIOS, Scenario, make_scenario
from torchrl_safe_marl.envs.simulator import ParticleSimulator
from torchrl_safe_marl.envs.torchrl import ParticleEnv
from torchrl_safe_marl.envs.world import EntitySpec, World

__all__ = [
    "SCENARIOS",
    "EntitySpec",
    "ParticleEnv",
    "ParticleSimulator",
    "Scenario",
    "World",
    "make_scenario",
]
