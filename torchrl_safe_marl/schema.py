"""The training config's schema: a dataclass a config group, in Hydra's ConfigStore.

``conf/config.yaml`` composes onto :class:`TrainConfig`, which types every group with its
schema below, and the options whose keys go beyond their group's (``collector=multi_sync``,
``safety=layer``, ``algo=maddpg``, ``algo=reinforce``) pull in their own. So a value of
the wrong type fails while Hydra composes, naming the key (``collector.total_frames=abc``),
and so does a key a closed group does not have (``algo.tua=0.1``).

What a type cannot say, :func:`problems` checks after composition (through
:func:`torchrl_safe_marl.training.config.validate`, one line a problem, naming the key):
a name that must be in one of the code's registries (:func:`known`: ``critic.kind`` in
:data:`~torchrl_safe_marl.modules.CRITIC_KINDS`) and a number's range (:func:`positive`,
:func:`within`, :func:`at_least`). A field names its registry as ``"module:NAME"``, read
when the check runs: the registry stays the only list of the allowed names, and this
module imports nothing of the package (``torchrl_safe_marl.config_dir`` imports it to
register the schemas before Hydra composes). The names of the training app's own options
(:data:`COLLECTORS`, :data:`LOGGERS`, :data:`STORAGES`, :data:`PRETRAIN_BEHAVIOURS`) are
declared here, since ``training`` imports this module: the schema sits in the training
layer and reads only the registries below it. The checks read the config's values, not
its types, so they also hold for a config composed without these schemas (a user's
own primary config, a checkpoint's ``config``).

``env``, ``critic`` and ``exploration`` are ``extensible``: besides the keys every
option has, they hold the parameters of their scenario or class (``env.n_agents``,
``critic.k``, ``exploration.theta``), which the scenario or class checks, and the
critic's keys must be keywords of the critic class (:func:`known`'s ``parameters``).

Schemas in the ConfigStore (group ``schema``; the defaults list of each file below names its
own, as ``optional``: composing ``conf/`` without this module registered gives no types):

- ``train``: ``config.yaml``, the whole config, each group at its base schema;
- ``collector_multi_sync``: ``collector/multi_sync.yaml`` (``num_workers``);
- ``algo_off_policy``: ``algo/maddpg.yaml`` and ``iddpg.yaml`` (target networks, replay);
- ``algo_lagrangian``: ``algo/maddpg_lagrangian.yaml`` (a cost limit and λ's rule);
- ``algo_reinforce``: ``algo/reinforce.yaml`` (on-policy, with a baseline);
- ``safety_layer``: ``safety/layer.yaml`` and ``learned.yaml`` (the layer and its model).
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import import_module
from typing import Any, ClassVar, get_type_hints

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

# ``algo.name``: the algorithm classes (their ``on_policy`` says which learn from their own batch)
ALGORITHMS = "torchrl_safe_marl.algorithms:ALGORITHMS"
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


def registry(path: str) -> Mapping[str, Any] | tuple[str, ...]:
    """The registry ``"module:NAME"`` (a mapping from the names, or a tuple of them)."""
    module, name = path.split(":")
    return getattr(import_module(module), name)


def known(path: str, parameters: tuple[str, ...] | None = None) -> Any:
    """A name from the registry ``path`` (``"module:NAME"``).

    With ``parameters``, the registry maps each name to a class and every other key of
    the group must be a keyword of that class but those the builder passes itself
    (``parameters``): a key meant for another kind (``critic.k`` with
    ``critic=centralized``) fails here rather than in a constructor.
    """

    def check(key: str, value: Any, node: DictConfig) -> str | None:
        names = registry(path)
        if not isinstance(value, str) or value not in names:
            listed = sorted(names) if isinstance(names, Mapping) else list(names)
            return f"{key}={value!r} is unknown; known: {listed}"
        if parameters is None:
            return None
        takes = set(inspect.signature(names[value]).parameters) - set(parameters)
        name = key.rpartition(".")[2]
        unknown = sorted(set(node) - {name} - takes)
        if unknown:
            section = key.rpartition(".")[0]
            return (
                f"{', '.join(f'{section}.{other}' for other in unknown)}: not a parameter of "
                f"{section}={value}, which takes {', '.join(sorted(takes))}"
            )
        return None

    return field(default=MISSING, metadata={"check": check, "registry": path})


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def positive(integer: bool = False) -> Any:
    """A number above 0 (with ``integer``, a whole one)."""
    kind = "integer" if integer else "number"

    def check(key: str, value: Any, node: DictConfig) -> str | None:
        if not _is_number(value) or value <= 0 or (integer and not isinstance(value, int)):
            return f"{key} must be a positive {kind}, got {value!r}"
        return None

    return field(default=MISSING, metadata={"check": check})


def within(low: float, high: float, *, low_open: bool = False) -> Any:
    """A number in ``[low, high]``, or ``(low, high]`` with ``low_open``."""
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}]"

    def check(key: str, value: Any, node: DictConfig) -> str | None:
        above = _is_number(value) and (low < value if low_open else low <= value)
        if not (above and value <= high):
            return f"{key}={value} must be in {interval}"
        return None

    return field(default=MISSING, metadata={"check": check})


def at_least(low: float) -> Any:
    """A number of at least ``low``."""

    def check(key: str, value: Any, node: DictConfig) -> str | None:
        if not (_is_number(value) and value >= low):
            return f"{key}={value} must be at least {low:g}"
        return None

    return field(default=MISSING, metadata={"check": check})


@dataclass
class EnvConfig:
    """``conf/env/<scenario>.yaml``; the scenario's own parameters beside these."""

    extensible: ClassVar[bool] = True
    scenario: str = known("torchrl_safe_marl.envs:SCENARIOS")
    num_envs: int = positive()
    max_steps: int = positive()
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
class AlgoConfig:
    """What every ``conf/algo/*.yaml`` sets."""

    name: str = known(ALGORITHMS)
    gamma: float = within(0, 1, low_open=True)
    lr_actor: float = positive()
    lr_critic: float = positive()
    max_grad_norm: float | None = MISSING
    share_params: bool = MISSING
    num_cells: list[int] = MISSING


@dataclass
class ResidualGainsConfig:
    """``algo.residual_gains`` of ``conf/algo/maddpg.yaml``: the nominal controller's PD gains."""

    position: float = positive()
    velocity: float = at_least(0)


@dataclass
class OffPolicyAlgoConfig(AlgoConfig):
    """``conf/algo/maddpg.yaml`` and ``iddpg.yaml``."""

    tau: float = within(0, 1, low_open=True)
    others_actions: str = known("torchrl_safe_marl.objectives.maddpg:OTHERS_ACTIONS")
    policy_reg_coef: float = MISSING
    critic_action: str = known("torchrl_safe_marl.algorithms.maddpg:CRITIC_ACTIONS")
    correction_penalty: float = at_least(0)
    residual: bool = MISSING
    residual_scale: float = positive()
    residual_gains: ResidualGainsConfig = field(default_factory=ResidualGainsConfig)


@dataclass
class LagrangianConfig:
    """``algo.lagrangian`` of ``conf/algo/maddpg_lagrangian.yaml``: λ's update rule."""

    rule: str = known("torchrl_safe_marl.objectives:UPDATE_RULES")
    initial_value: float = at_least(0)
    lr: float = positive()
    kp: float = at_least(0)
    ki: float = at_least(0)
    kd: float = at_least(0)
    ema_alpha: float = within(0, 1)
    d_delay: int = positive(integer=True)
    max_value: float = positive()


@dataclass
class LagrangianAlgoConfig(OffPolicyAlgoConfig):
    """``conf/algo/maddpg_lagrangian.yaml``."""

    cost_limit: float = at_least(0)
    lagrangian: LagrangianConfig = field(default_factory=LagrangianConfig)


@dataclass
class ReinforceAlgoConfig(AlgoConfig):
    """``conf/algo/reinforce.yaml``."""

    lmbda: float = within(0, 1)
    normalize_advantage: bool = MISSING
    loss_critic_type: str = MISSING
    init_scale: float = MISSING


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


# the ConfigStore's group ``schema``: name -> schema (the options' defaults lists name them)
SCHEMAS: dict[str, type] = {
    "train": TrainConfig,
    "collector_multi_sync": MultiSyncCollectorConfig,
    "algo_off_policy": OffPolicyAlgoConfig,
    "algo_lagrangian": LagrangianAlgoConfig,
    "algo_reinforce": ReinforceAlgoConfig,
    "safety_layer": SafetyLayerConfig,
}


def _schemas_of(base: type) -> tuple[type, ...]:
    """``base`` and the schemas of :data:`SCHEMAS` that extend it (its options' own)."""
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
                yield from _problems_of(node[name], f"{key}.", _schemas_of(kinds[name]))
            continue
        check = item.metadata.get("check")
        problem = check(key, node[name], node) if check else None
        if problem is not None:
            yield problem


def problems(cfg: DictConfig) -> Iterator[str]:
    """What each group's schema rejects in ``cfg``, a message a problem, naming the key.

    Every field of a group's schemas (its base one and the variants of its options) that
    ``cfg`` sets is checked, whatever schema ``cfg`` was composed with, if any.
    """
    yield from _problems_of(cfg, "", (TrainConfig,))


def register(store: ConfigStore | None = None) -> None:
    """Put :data:`SCHEMAS` in the ConfigStore, as its group ``schema``."""
    store = store or ConfigStore.instance()
    for name, schema in SCHEMAS.items():
        store.store(
            group="schema", name=name, node=_root_node() if schema is TrainConfig else schema
        )


register()
