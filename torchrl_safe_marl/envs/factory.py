"""Build an env from a config mapping such as ``conf/env/<scenario>.yaml``."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from torchrl.envs import EnvBase

from torchrl_safe_marl.envs.scenarios import SCENARIOS
from torchrl_safe_marl.envs.torchrl import ParticleEnv

ENV_KEYS = (
    "scenario",
    "num_envs",
    "max_steps",
    "seed",
    "action_format",
    "group_map",
    "device",
    "constraints",
)
# envs beside the particle world, by ``scenario`` name: "module:class", imported on first
# use (their optional extras are then needed), each built from the config's keys
# (``num_envs``, ``max_steps``, ``seed``, ``device``, ``constraints`` and its own)
EXTERNAL_ENVS = {
    "pyflyt_swarm": "torchrl_safe_marl.envs.quadrotor.batched:QuadXSwarmBatchEnv",
}
ENV_NAMES = (*SCENARIOS, *EXTERNAL_ENVS)  # every name ``scenario`` may take
# the particle world's own keys, which an external env does not take
PARTICLE_KEYS = ("action_format", "group_map")


def make_env(cfg: Mapping[str, Any], **overrides: Any) -> EnvBase:
    """A :class:`ParticleEnv` from a flat config, or the env of :data:`EXTERNAL_ENVS`
    its ``scenario`` names (``pyflyt_swarm``: PyFlyt's quadrotors).

    The keys :data:`ENV_KEYS` configure the env (``constraints: false`` leaves the
    constraint keys out, for runs that read none of them); every other key is a
    parameter of the scenario (``n_agents``, ``n_obstacles``, …). ``overrides`` take precedence
    (e.g. ``num_envs`` for an evaluation env).

    Examples:
        >>> env = make_env({"scenario": "navigation", "num_envs": 4, "n_agents": 3})
        >>> env.batch_size
        torch.Size([4])
    """
    cfg = {**dict(cfg), **overrides}
    if "scenario" not in cfg:
        raise ValueError("env config needs a 'scenario' key (e.g. scenario: navigation)")
    if cfg["scenario"] in EXTERNAL_ENVS:
        module, name = EXTERNAL_ENVS[cfg.pop("scenario")].split(":")
        for key in PARTICLE_KEYS:
            if key in cfg:
                raise ValueError(f"{key} is the particle world's; {name} takes no {key}")
        return getattr(importlib.import_module(module), name)(**cfg)
    env_kwargs = {key: cfg.pop(key) for key in ENV_KEYS if key in cfg}
    return ParticleEnv(**env_kwargs, **cfg)
