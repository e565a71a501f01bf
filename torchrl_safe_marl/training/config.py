"""Early checks of a composed training config, each error naming the bad key.

A group's own values are typed and checked by its schema (:mod:`torchrl_safe_marl.schema`);
:func:`validate` adds the checks of values that must agree across groups. The registries of
the names the schema checks live with their code (``algo.name``: ``algorithms.ALGORITHMS``,
``env.scenario``: ``envs.SCENARIOS``, ``critic.kind``: ``modules.CRITIC_KINDS``, ...);
those of the training app's own options (``collector.kind``, ``logger.backend``,
``buffer.storage``, ``safety.pretrain.behaviour``) in :mod:`torchrl_safe_marl.schema`.
"""

from __future__ import annotations

from omegaconf import DictConfig

from torchrl_safe_marl import schema
from torchrl_safe_marl.errors import ConfigError


def validate(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` for the first value that cannot be used, naming its key.

    Each group's own values are checked against its schema (:func:`torchrl_safe_marl.schema.problems`:
    registry names, ranges); the checks here are those of values that must agree across
    groups.
    """
    for problem in schema.problems(cfg):
        raise ConfigError(problem)
    if _on_policy(cfg):
        _validate_on_policy(cfg)
    elif cfg.algo.name == "iddpg" and cfg.critic.kind != "independent":
        raise ConfigError(
            f"algo=iddpg trains independent learners and needs critic=independent, got critic={cfg.critic.kind}"
        )
    if cfg.critic.kind == "knn":
        n_agents = cfg.env.get("n_agents")
        if n_agents is not None and not 1 <= cfg.critic.k < n_agents:
            raise ConfigError(
                f"critic.k={cfg.critic.k} must satisfy 1 <= k < env.n_agents={n_agents}"
            )
    _validate_frames_per_batch(cfg)


def _on_policy(cfg: DictConfig) -> bool:
    """Whether ``algo.name``'s algorithm learns from the batch it collects (REINFORCE)."""
    return schema.registry(schema.ALGORITHMS)[cfg.algo.name].on_policy


def _validate_frames_per_batch(cfg: DictConfig) -> None:
    """A batch is whole steps of every world of every worker (on-policy: whole episodes)."""
    workers = cfg.collector.get("num_workers", 1)
    unit, what = cfg.env.num_envs, f"env.num_envs={cfg.env.num_envs}"
    if _on_policy(cfg):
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
