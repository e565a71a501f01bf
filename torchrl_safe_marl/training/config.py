"""Early checks of a composed training config, each error naming the bad key.

A group's own values are typed and checked by its schema (:mod:`torchrl_safe_marl.schema`);
:func:`validate` adds the checks of values that must agree across groups: those of one
algorithm are its class's ``validate`` (read through ``ALGORITHMS``: REINFORCE's critic,
exploration, safety layer and warm-up, ``algo=iddpg``'s critic), those here every run's
(the KNN critic's ``k``, the batch of whole steps). The registries of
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
    groups (those of one algorithm: its class's ``validate``).
    """
    for problem in schema.problems(cfg):
        raise ConfigError(problem)
    _algorithm(cfg).validate(cfg)
    if cfg.critic.kind == "knn":
        n_agents = cfg.env.get("n_agents")
        if n_agents is not None and not 1 <= cfg.critic.k < n_agents:
            raise ConfigError(
                f"critic.k={cfg.critic.k} must satisfy 1 <= k < env.n_agents={n_agents}"
            )
    _validate_frames_per_batch(cfg)


def _algorithm(cfg: DictConfig) -> type:
    """The class of ``algo.name`` in ``ALGORITHMS`` (the schema checked the name)."""
    return schema.registry(schema.ALGORITHMS)[cfg.algo.name]


def _on_policy(cfg: DictConfig) -> bool:
    """Whether ``algo.name``'s algorithm learns from the batch it collects (REINFORCE)."""
    return _algorithm(cfg).on_policy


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
