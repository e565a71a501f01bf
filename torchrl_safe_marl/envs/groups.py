"""The groups of agents of a TorchRL env over :class:`~torchrl_safe_marl.envs.ParticleEnv`
(or an env with its keys, such as the PyFlyt swarm's ``QuadXSwarmBatchEnv``).

What the networks, the losses and the metrics need to know of each group (its size, its
observation and action widths, its teams), read from the env's specs under any stack of
transforms.
"""

from __future__ import annotations

from dataclasses import dataclass

from torchrl.envs import EnvBase, TransformedEnv

from torchrl_safe_marl.envs.actuators import Actuator
from torchrl_safe_marl.envs.torchrl import ParticleEnv


@dataclass
class Agents:
    """What the networks and the metrics need to know of the env's group of agents."""

    group: str
    n_agents: int
    observation_dim: int
    action_dim: int
    has_position: bool
    teams: dict[str, slice]  # the scenario's teams in the group where it holds several, else {}


def base_env(env: EnvBase) -> ParticleEnv | EnvBase:
    """The :class:`ParticleEnv` (or the env with its keys) under a stack of transforms."""
    return env.base_env if isinstance(env, TransformedEnv) else env


def actuator_of(env: EnvBase) -> Actuator | None:
    """The actuator of the particle world's scenario (the UAV's thrust), or ``None``
    where the scenario has none or the env is not the particle world."""
    scenario = getattr(base_env(env), "scenario", None)
    return None if scenario is None else scenario.actuator()


def groups_of(env: EnvBase) -> dict[str, Agents]:
    """Every agent group of ``env`` and its sizes, in the env's group order."""
    base = base_env(env)
    groups = {}
    for group in base.group_map:
        observation = env.observation_spec[group, "observation"]
        action = env.full_action_spec[group, "action"]
        teams = base.teams_of(group)
        groups[group] = Agents(
            group=group,
            n_agents=observation.shape[-2],
            observation_dim=observation.shape[-1],
            action_dim=action.shape[-1],
            has_position=(group, "position") in env.observation_spec.keys(True),
            teams=teams if len(teams) > 1 else {},
        )
    return groups


def agents_of(env: EnvBase) -> Agents:
    """The single agent group of ``env`` and its sizes, for what needs one group."""
    groups = groups_of(env)
    if len(groups) != 1:
        raise ValueError(
            f"this needs one group of agents, the env has {list(groups)}; set "
            "env.group_map=all_in_one where the groups' sizes agree"
        )
    return next(iter(groups.values()))
