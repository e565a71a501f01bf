"""Scenario registry: ``make_scenario("navigation", n_agents=3)``."""

from __future__ import annotations

import inspect

from torchrl_safe_marl.envs.scenarios.base import Constraints, Scenario
from torchrl_safe_marl.envs.scenarios.formation import Formation
from torchrl_safe_marl.envs.scenarios.navigation import Navigation
from torchrl_safe_marl.envs.scenarios.obstacles import Obstacles
from torchrl_safe_marl.envs.scenarios.push import Push
from torchrl_safe_marl.envs.scenarios.speaker_listener import SpeakerListener
from torchrl_safe_marl.envs.scenarios.swarm import Swarm
from torchrl_safe_marl.envs.scenarios.tag import Tag
from torchrl_safe_marl.envs.scenarios.uav import UAV
from torchrl_safe_marl.envs.scenarios.unicycle import Unicycle
from torchrl_safe_marl.envs.scenarios.world_comm import WorldComm

SCENARIOS: dict[str, type[Scenario]] = {
    cls.name: cls
    for cls in (
        Navigation,
        Obstacles,
        Formation,
        UAV,
        Tag,
        Unicycle,
        SpeakerListener,
        Push,
        WorldComm,
        Swarm,
    )
}


def make_scenario(name: str | Scenario, **kwargs) -> Scenario:
    """Build a scenario by its public name, with its parameters as keywords.

    Raises:
        ValueError: for an unknown name (listing the known ones) or an unknown
            parameter (listing the scenario's parameters).
    """
    if isinstance(name, Scenario):
        if kwargs:
            raise ValueError(f"parameters {sorted(kwargs)} given with an already built scenario")
        return name
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known scenarios: {sorted(SCENARIOS)}")
    cls = SCENARIOS[name]
    accepted = list(inspect.signature(cls.__init__).parameters)[1:]
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise ValueError(
            f"scenario {name!r} has no parameter(s) {unknown}; its parameters are {accepted}"
        )
    return cls(**kwargs)


__all__ = ["SCENARIOS", "Constraints", "Scenario", "make_scenario"]
