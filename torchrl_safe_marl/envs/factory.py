"""Build an env from a config mapping such as ``conf/env/<scenario>.yaml``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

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


def make_env(cfg: Mapping[str, Any], **overrides: Any) -> ParticleEnv:
    """A :class:`ParticleEnv` from a flat config.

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
    env_kwargs = {key: cfg.pop(key) for key in ENV_KEYS if key in cfg}
    return ParticleEnv(**env_kwargs, **cfg)
