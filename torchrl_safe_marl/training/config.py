"""Early checks of a composed training config, each error naming the bad key."""

from __future__ import annotations

from omegaconf import DictConfig

from torchrl_safe_marl.envs import SCENARIOS
from torchrl_safe_marl.modules import CRITIC_KINDS, EXPLORATION_KINDS

ALGOS = ("maddpg", "iddpg")
OTHERS_ACTIONS = ("batch", "policy")
LOGGERS = ("tensorboard", "csv", "none")


class ConfigError(ValueError):
    """A config value that cannot be used; the message names the key."""


def _positive(cfg: DictConfig, key: str) -> None:
    value = cfg
    for part in key.split("."):
        value = value[part]
    if not isinstance(value, int | float) or value <= 0:
        raise ConfigError(f"{key} must be a positive number, got {value!r}")


def validate(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` for unknown or inconsistent values."""
    if cfg.env.scenario not in SCENARIOS:
        raise ConfigError(
            f"env.scenario={cfg.env.scenario!r} is unknown; known: {sorted(SCENARIOS)}"
        )
    if cfg.algo.name not in ALGOS:
        raise ConfigError(f"algo.name={cfg.algo.name!r} is unknown; known: {list(ALGOS)}")
    if cfg.critic.kind not in CRITIC_KINDS:
        raise ConfigError(
            f"critic.kind={cfg.critic.kind!r} is unknown; known: {sorted(CRITIC_KINDS)}"
        )
    if cfg.exploration.kind not in EXPLORATION_KINDS:
        raise ConfigError(
            f"exploration.kind={cfg.exploration.kind!r} is unknown; known: {sorted(EXPLORATION_KINDS)}"
        )
    if cfg.logger.backend not in LOGGERS:
        raise ConfigError(
            f"logger.backend={cfg.logger.backend!r} is unknown; known: {list(LOGGERS)}"
        )
    if cfg.algo.others_actions not in OTHERS_ACTIONS:
        raise ConfigError(
            f"algo.others_actions={cfg.algo.others_actions!r} is unknown; known: {list(OTHERS_ACTIONS)}"
        )
    if cfg.algo.name == "iddpg" and cfg.critic.kind != "independent":
        raise ConfigError(
            f"algo=iddpg trains independent learners and needs critic=independent, got critic={cfg.critic.kind}"
        )
    if cfg.critic.kind == "knn":
        n_agents = cfg.env.get("n_agents")
        if n_agents is not None and not 1 <= cfg.critic.k < n_agents:
            raise ConfigError(
                f"critic.k={cfg.critic.k} must satisfy 1 <= k < env.n_agents={n_agents}"
            )
    for key in (
        "collector.frames_per_batch",
        "collector.total_frames",
        "buffer.size",
        "buffer.batch_size",
        "train.updates_per_batch",
        "eval.interval_frames",
        "eval.episodes",
        "checkpoint.interval_frames",
        "env.num_envs",
        "env.max_steps",
        "algo.lr_actor",
        "algo.lr_critic",
    ):
        _positive(cfg, key)
    if cfg.collector.frames_per_batch % cfg.env.num_envs:
        raise ConfigError(
            f"collector.frames_per_batch={cfg.collector.frames_per_batch} must be a multiple of "
            f"env.num_envs={cfg.env.num_envs}"
        )
    if not 0 < cfg.algo.gamma <= 1:
        raise ConfigError(f"algo.gamma={cfg.algo.gamma} must be in (0, 1]")
    if not 0 < cfg.algo.tau <= 1:
        raise ConfigError(f"algo.tau={cfg.algo.tau} must be in (0, 1]")
