"""Early checks of a composed training config, each error naming the bad key."""

from __future__ import annotations

import inspect
from collections.abc import Iterator
from contextlib import contextmanager

from omegaconf import DictConfig

from torchrl_safe_marl.envs import SCENARIOS
from torchrl_safe_marl.modules import CRITIC_KINDS, EXPLORATION_KINDS

OFF_POLICY_ALGOS = ("maddpg", "iddpg")
ON_POLICY_ALGOS = ("reinforce",)
ALGOS = OFF_POLICY_ALGOS + ON_POLICY_ALGOS
OTHERS_ACTIONS = ("batch", "policy")
LOGGERS = ("tensorboard", "csv", "none")
COLLECTORS = ("sync", "multi_sync")
STORAGES = ("memory", "memmap")
CRITIC_ACTIONS = ("executed", "proposed")
# critic constructor arguments that builders.build_critic passes from the env and the run
CRITIC_PROVIDED = ("n_agent_inputs", "n_agent_actions", "n_agents", "group", "device")


class ConfigError(ValueError):
    """A config value that cannot be used; the message names the key."""


@contextmanager
def config_section(section: str) -> Iterator[None]:
    """Re-raise what a constructor rejects in ``cfg.<section>`` as a :class:`ConfigError`.

    The checks of each value live with the class that takes it (``theta`` of the OU
    noise, ``solver`` of the safety layer); this names the config group they came from.
    """
    try:
        yield
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        raise ConfigError(f"{section}: {error}") from error


def _positive(cfg: DictConfig, key: str) -> None:
    value = cfg
    for part in key.split("."):
        value = value[part]
    if not isinstance(value, int | float) or value <= 0:
        raise ConfigError(f"{key} must be a positive number, got {value!r}")


def _check_keys_are_parameters(
    cfg: DictConfig, section: str, cls: type, provided: tuple[str, ...]
) -> None:
    """Every key of ``cfg[section]`` but ``kind`` must be a keyword of ``cls`` that the
    builder does not pass itself (``provided``), so that a key meant for another kind
    (``critic.k`` with ``critic=centralized``) fails here rather than in a constructor."""
    takes = set(inspect.signature(cls).parameters) - set(provided)
    unknown = sorted(set(cfg[section]) - {"kind"} - takes)
    if unknown:
        kind = cfg[section].kind
        raise ConfigError(
            f"{', '.join(f'{section}.{key}' for key in unknown)}: not a parameter of "
            f"{section}={kind}, which takes {', '.join(sorted(takes))}"
        )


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
    _check_keys_are_parameters(cfg, "critic", CRITIC_KINDS[cfg.critic.kind], CRITIC_PROVIDED)
    if cfg.exploration.kind not in EXPLORATION_KINDS:
        raise ConfigError(
            f"exploration.kind={cfg.exploration.kind!r} is unknown; known: {sorted(EXPLORATION_KINDS)}"
        )
    if cfg.logger.backend not in LOGGERS:
        raise ConfigError(
            f"logger.backend={cfg.logger.backend!r} is unknown; known: {list(LOGGERS)}"
        )
    if cfg.collector.kind not in COLLECTORS:
        raise ConfigError(
            f"collector.kind={cfg.collector.kind!r} is unknown; known: {list(COLLECTORS)}"
        )
    if cfg.buffer.get("storage", "memory") not in STORAGES:
        raise ConfigError(
            f"buffer.storage={cfg.buffer.storage!r} is unknown; known: {list(STORAGES)}"
        )
    if cfg.algo.name in ON_POLICY_ALGOS:
        _validate_on_policy(cfg)
    else:
        _validate_off_policy(cfg)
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
    _validate_frames_per_batch(cfg)
    if not 0 < cfg.algo.gamma <= 1:
        raise ConfigError(f"algo.gamma={cfg.algo.gamma} must be in (0, 1]")


def _validate_frames_per_batch(cfg: DictConfig) -> None:
    """A batch is whole steps of every world of every worker (on-policy: whole episodes)."""
    workers = cfg.collector.get("num_workers", 1)
    if cfg.collector.kind == "multi_sync" and (not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"collector.num_workers must be a positive integer, got {workers!r}")
    unit, what = cfg.env.num_envs, f"env.num_envs={cfg.env.num_envs}"
    if cfg.algo.name in ON_POLICY_ALGOS:
        unit *= cfg.env.max_steps
        what += f" × env.max_steps={cfg.env.max_steps} (whole episodes)"
    if cfg.collector.kind == "multi_sync":
        unit *= workers
        what += f" × collector.num_workers={workers}"
    if cfg.collector.frames_per_batch % unit:
        raise ConfigError(
            f"collector.frames_per_batch={cfg.collector.frames_per_batch} must be a multiple of "
            f"{what}"
        )


def _validate_off_policy(cfg: DictConfig) -> None:
    """MADDPG and independent DDPG: replay, target networks, exploration noise."""
    if cfg.algo.others_actions not in OTHERS_ACTIONS:
        raise ConfigError(
            f"algo.others_actions={cfg.algo.others_actions!r} is unknown; known: {list(OTHERS_ACTIONS)}"
        )
    if cfg.algo.name == "iddpg" and cfg.critic.kind != "independent":
        raise ConfigError(
            f"algo=iddpg trains independent learners and needs critic=independent, got critic={cfg.critic.kind}"
        )
    if not 0 < cfg.algo.tau <= 1:
        raise ConfigError(f"algo.tau={cfg.algo.tau} must be in (0, 1]")
    if cfg.safety.enabled and cfg.safety.critic_action not in CRITIC_ACTIONS:
        raise ConfigError(
            f"safety.critic_action={cfg.safety.critic_action!r} is unknown; known: {list(CRITIC_ACTIONS)}"
        )
    if cfg.safety.enabled and not cfg.safety.correction_penalty >= 0:
        raise ConfigError(
            f"safety.correction_penalty={cfg.safety.correction_penalty} must be at least 0"
        )


def _validate_on_policy(cfg: DictConfig) -> None:
    """REINFORCE: own-observation baseline, the policy's own sampling, no warm-up."""
    name = cfg.algo.name
    if cfg.critic.kind != "independent":
        raise ConfigError(
            f"algo={name} learns a state-value baseline on each agent's own observation and "
            f"needs critic=independent, got critic={cfg.critic.kind}"
        )
    if cfg.exploration.kind != "none":
        raise ConfigError(
            f"algo={name} explores by sampling its stochastic policy and needs exploration=none, "
            f"got exploration={cfg.exploration.kind}"
        )
    if cfg.safety.enabled:
        raise ConfigError(f"algo={name} does not support the safety layer: use safety=off")
    if cfg.collector.init_random_frames:
        raise ConfigError(
            f"algo={name} learns on-policy from its own actions only and needs "
            f"collector.init_random_frames=0, got {cfg.collector.init_random_frames}"
        )
    if not 0 <= cfg.algo.lmbda <= 1:
        raise ConfigError(f"algo.lmbda={cfg.algo.lmbda} must be in [0, 1]")
