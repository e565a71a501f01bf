"""The training config's schema: a dataclass a config group, in Hydra's ConfigStore.

``conf/config.yaml`` composes onto :class:`TrainConfig`, which types every group with its
schema below, and the options whose keys go beyond their group's (``collector=multi_sync``,
``safety=layer``, each ``algo=<name>``) pull in their own. So a value of the wrong type
fails while Hydra composes, naming the key (``collector.total_frames=abc``), and so does a
key a closed group does not have (``algo.tua=0.1``).

What a type cannot say, :func:`problems` checks after composition (through
:func:`torchrl_safe_marl.training.config.validate`, one line a problem, naming the key):
a name that must be in one of the code's registries (:func:`known`: ``critic.kind`` in
:data:`~torchrl_safe_marl.modules.CRITIC_KINDS`) and a number's range (:func:`positive`,
:func:`within`, :func:`at_least`). These fields are declared in
:mod:`torchrl_safe_marl.algorithms.config`, where the algorithms' own config dataclasses
take them too; a field names its registry as ``"module:NAME"``, read when the check
runs, so the registry stays the only list of the allowed names. The names of the
training app's own options (:data:`COLLECTORS`, :data:`LOGGERS`, :data:`STORAGES`,
:data:`PRETRAIN_BEHAVIOURS`) are declared here, since ``training`` imports this module:
the schema sits in the training layer and reads only the layers below it. The checks
read the config's values, not its types, so they also hold for a config composed without
these schemas (a user's own primary config, a checkpoint's ``config``).

The ``algo`` group's schemas are the algorithms' own: each class of
:data:`~torchrl_safe_marl.algorithms.ALGORITHMS` names its config dataclass
(``MADDPG.config_class``, beside the class) and :func:`algo_schemas` reads them from the
registry, so adding an algorithm adds no line here. ``algo`` is checked with the config
class of ``algo.name``'s algorithm.

``env``, ``critic`` and ``exploration`` are ``extensible``: besides the keys every
option has, they hold the parameters of their scenario or class (``env.n_agents``,
``critic.k``, ``exploration.theta``), which the scenario or class checks, and the
critic's keys must be keywords of the critic class (:func:`known`'s ``parameters``).

Schemas in the ConfigStore (group ``schema``; the defaults list of each file below names its
own, as ``optional``: composing ``conf/`` without this module registered gives no types):

- ``train``: ``config.yaml``, the whole config, each group at its base schema;
- ``collector_multi_sync``: ``collector/multi_sync.yaml`` (``num_workers``);
- ``safety_layer``: ``safety/layer.yaml`` and ``learned.yaml`` (the layer and its model);
- ``algo_<name>``: ``algo/<name>.yaml``, the ``config_class`` of ``ALGORITHMS[name]``
  (``algo/iddpg.yaml`` extends ``maddpg.yaml`` and so takes ``algo_maddpg``);
- ``env_particle``: the particle world's ``action_format`` and ``group_map``, named by no
  file (a scenario's file holds parameters beyond any schema) and checked where set.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, get_type_hints

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from torchrl_safe_marl.algorithms.config import (
    ALGORITHMS,
    AlgoConfig,
    at_least,
    known,
    positive,
    registry,
    within,
)

__all__ = [
    "ALGORITHMS",
    "AlgoConfig",
    "SCHEMAS",
    "TrainConfig",
    "algo_schemas",
    "at_least",
    "known",
    "positive",
    "problems",
    "register",
    "registry",
    "schemas",
    "within",
]
# The names of the training app's own options (``training`` takes them: the collector, the
# logger, the replay storage, the behaviour of the constraint model's pretraining). They sit
# here, not in ``training``, because ``training`` imports this module (to validate a config):
# a registry there would make the two import each other.
COLLECTORS = ("sync", "multi_sync")
LOGGERS = ("tensorboard", "csv", "none")
STORAGES = ("memory", "memmap")
PRETRAIN_BEHAVIOURS = ("random", "scripted")  # the actions of Dalal's step 1
# critic constructor arguments that the builder passes from the env and the run
CRITIC_PROVIDED = ("n_agent_inputs", "n_agent_actions", "n_agents", "group", "device")


@dataclass
class EnvConfig:
    """``conf/env/<scenario>.yaml``; the scenario's own parameters beside these."""

    extensible: ClassVar[bool] = True
    scenario: str = known("torchrl_safe_marl.envs.factory:ENV_NAMES")
    num_envs: int = positive()
    max_steps: int = positive()


@dataclass
class ParticleEnvConfig(EnvConfig):
    """The particle world's own keys (its scenarios' files set them; ``pyflyt_swarm``'s,
    an env of its own, has none), checked wherever a config sets them."""

    action_format: str = known("torchrl_safe_marl.envs.simulator:ACTION_FORMATS")
    group_map: str = known("torchrl_safe_marl.envs.torchrl:GROUP_MAPS")


@dataclass
class CollectorConfig:
    """``conf/collector/sync.yaml``."""

    kind: str = known("torchrl_safe_marl.schema:COLLECTORS")
    frames_per_batch: int = positive()
    total_frames: int = positive()
    init_random_frames: int = MISSING


@dataclass
class MultiSyncCollectorConfig(CollectorConfig):
    """``conf/collector/multi_sync.yaml``."""

    num_workers: int = positive(integer=True)


@dataclass
class CriticConfig:
    """``conf/critic/*.yaml``; the critic class's own keywords beside these (``k``)."""

    extensible: ClassVar[bool] = True
    kind: str = known("torchrl_safe_marl.modules:CRITIC_KINDS", parameters=CRITIC_PROVIDED)
    num_cells: list[int] = MISSING
    share_params: bool = MISSING


@dataclass
class ExplorationConfig:
    """``conf/exploration/*.yaml``; the noise's own parameters beside the kind."""

    extensible: ClassVar[bool] = True
    kind: str = known("torchrl_safe_marl.modules:EXPLORATION_KINDS")


@dataclass
class SafetyConfig:
    """``conf/safety/off.yaml``."""

    enabled: bool = MISSING


@dataclass
class PretrainConfig:
    """``safety.pretrain``: the learned constraint model's data and fit."""

    episodes: int = MISSING
    hidden: int = MISSING
    epochs: int = MISSING
    batch_size: int = MISSING
    lr: float = MISSING
    action_input: bool = MISSING
    partner_observation: bool = MISSING
    behaviour: str = known("torchrl_safe_marl.schema:PRETRAIN_BEHAVIOURS")
    random_fraction: float = MISSING
    action_noise: float = MISSING
    near_weight: float = MISSING
    hold: int = positive(integer=True)
    load: str | None = MISSING


@dataclass
class SafetyLayerConfig(SafetyConfig):
    """``conf/safety/layer.yaml`` (and ``learned.yaml``)."""

    model: str = known("torchrl_safe_marl.safety:SAFETY_MODELS")
    solver: str = known("torchrl_safe_marl.safety.layer:SOLVERS")
    soft: bool = MISSING
    rho: float = MISSING
    thresholds: Any = MISSING  # one C_k for all constraints, or one a constraint
    margin: float = MISSING
    iterations: int = MISSING
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)


@dataclass
class LoggerConfig:
    """``conf/logger/*.yaml``."""

    backend: str = known("torchrl_safe_marl.schema:LOGGERS")


@dataclass
class BufferConfig:
    size: int = positive()
    batch_size: int = positive()
    storage: str = known("torchrl_safe_marl.schema:STORAGES")
    scratch_dir: str = MISSING


@dataclass
class TrainLoopConfig:
    updates_per_batch: int = positive()


@dataclass
class EvalConfig:
    interval_frames: int = positive()
    episodes: int = positive()


@dataclass
class CheckpointConfig:
    interval_frames: int = positive()
    buffer: bool = MISSING


@dataclass
class TrainConfig:
    """``conf/config.yaml``: the groups in the order of its defaults list, then its own keys."""

    env: EnvConfig = field(default_factory=EnvConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    seed: int = MISSING
    device: str = MISSING
    torch_threads: int = MISSING
    buffer: BufferConfig = field(default_factory=BufferConfig)
    train: TrainLoopConfig = field(default_factory=TrainLoopConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    resume: str | None = MISSING
    progress_bar: bool = MISSING
    run_dir: str = MISSING


# the ConfigStore's group ``schema`` but the algorithms' (:func:`algo_schemas`): name ->
# schema (the options' defaults lists name them)
SCHEMAS: dict[str, type] = {
    "train": TrainConfig,
    "collector_multi_sync": MultiSyncCollectorConfig,
    "safety_layer": SafetyLayerConfig,
    "env_particle": ParticleEnvConfig,
}


def algo_schemas() -> dict[str, type[AlgoConfig]]:
    """``algo_<name>``: the config class of each algorithm of ``ALGORITHMS``, the schema
    that ``conf/algo/<name>.yaml`` names (read when called: the registry is the list)."""
    return {
        f"algo_{name}": algorithm.config_class for name, algorithm in registry(ALGORITHMS).items()
    }


def schemas() -> dict[str, type]:
    """Every schema of the ConfigStore's group ``schema``: :data:`SCHEMAS` and the algorithms'."""
    return {**SCHEMAS, **algo_schemas()}


def _schemas_of(base: type, node: DictConfig) -> tuple[type, ...]:
    """The schemas of the group ``node`` typed ``base``: ``base`` and those of :data:`SCHEMAS`
    that extend it (its options' own); for ``algo``, the config class of ``algo.name``'s
    algorithm (``AlgoConfig`` alone while the name is not a registered one)."""
    if base is AlgoConfig:
        name = node.name if "name" in node else None
        algorithms = registry(ALGORITHMS)
        if isinstance(name, str) and name in algorithms:
            return (algorithms[name].config_class,)
        return (base,)
    return (base, *(s for s in SCHEMAS.values() if s is not base and issubclass(s, base)))


def _root_node() -> DictConfig:
    """:class:`TrainConfig`, its extensible groups open to keys beyond their schema."""
    node = OmegaConf.structured(TrainConfig)
    for name, kind in get_type_hints(TrainConfig).items():
        if getattr(kind, "extensible", False):
            OmegaConf.set_struct(node[name], False)
    return node


def _problems_of(node: DictConfig, prefix: str, schemas: tuple[type, ...]) -> Iterator[str]:
    """What the fields of ``schemas`` (a base schema and its variants) reject in ``node``."""
    kinds: dict[str, Any] = {}
    fields: dict[str, dataclasses.Field] = {}
    for schema in schemas:
        kinds = get_type_hints(schema) | kinds
        fields |= {
            item.name: item for item in dataclasses.fields(schema) if item.name not in fields
        }
    for name, item in fields.items():
        key = f"{prefix}{name}"
        if name not in node:  # absent (a config composed without the schema), or '???'
            if OmegaConf.is_missing(node, name):
                yield f"{key} has no value ('???'): set it in its option's file or as {key}=..."
            continue
        if dataclasses.is_dataclass(kinds[name]):
            if isinstance(node[name], DictConfig):
                variants = _schemas_of(kinds[name], node[name])
                yield from _problems_of(node[name], f"{key}.", variants)
            continue
        check = item.metadata.get("check")
        problem = check(key, node[name], node) if check else None
        if problem is not None:
            yield problem


def problems(cfg: DictConfig) -> Iterator[str]:
    """What each group's schema rejects in ``cfg``, a message a problem, naming the key.

    Every field of a group's schemas (its base one and the variants of its options;
    ``algo``'s: the config class of ``algo.name``'s algorithm) that ``cfg`` sets is
    checked, whatever schema ``cfg`` was composed with, if any.
    """
    yield from _problems_of(cfg, "", (TrainConfig,))


def register(store: ConfigStore | None = None) -> None:
    """Put :func:`schemas` in the ConfigStore, as its group ``schema``."""
    store = store or ConfigStore.instance()
    for name, schema in schemas().items():
        store.store(
            group="schema", name=name, node=_root_node() if schema is TrainConfig else schema
        )


register()
