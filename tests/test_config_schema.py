"""The structured config: types while composing, registry names and ranges in one line."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import get_type_hints

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import DictConfig, OmegaConf

from torchrl_safe_marl import schema
from torchrl_safe_marl.algorithms import ALGORITHMS
from torchrl_safe_marl.config_dir import CONFIG_PATH
from torchrl_safe_marl.envs import SCENARIOS
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.modules import CRITIC_KINDS, EXPLORATION_KINDS
from torchrl_safe_marl.training.config import validate

ROOT = Path(__file__).resolve().parents[1]


def _compose(overrides: list[str] = ()) -> DictConfig:
    with initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _registries(schema_class: type, prefix: str = "") -> list[tuple[str, str]]:
    """(key, registry path) of every field of ``schema_class`` that names a registry."""
    found = []
    hints = get_type_hints(schema_class)
    for item in dataclasses.fields(schema_class):
        if "registry" in item.metadata:
            found.append((prefix + item.name, item.metadata["registry"]))
        if dataclasses.is_dataclass(hints[item.name]):
            found += _registries(hints[item.name], f"{prefix}{item.name}.")
    return found


REGISTRIES = sorted({entry for cls in schema.schemas().values() for entry in _registries(cls)})


@pytest.mark.parametrize(("key", "path"), REGISTRIES)
def test_every_registry_a_schema_names_exists(key: str, path: str) -> None:
    names = schema.registry(path)
    assert len(names) > 0, key


def test_the_schema_reads_the_registries_themselves() -> None:
    """Not copies: a name added to a registry is allowed at once."""
    assert schema.registry("torchrl_safe_marl.envs:SCENARIOS") is SCENARIOS
    assert schema.registry("torchrl_safe_marl.modules:CRITIC_KINDS") is CRITIC_KINDS
    assert schema.registry("torchrl_safe_marl.modules:EXPLORATION_KINDS") is EXPLORATION_KINDS
    assert schema.registry("torchrl_safe_marl.algorithms:ALGORITHMS") is ALGORITHMS


@pytest.mark.parametrize(
    ("overrides", "types"),
    [
        ([], {"algo": "MADDPGConfig", "safety": "SafetyConfig"}),
        (["algo=iddpg"], {"algo": "MADDPGConfig", "critic": "CriticConfig"}),
        (["algo=maddpg_lagrangian"], {"algo": "MADDPGLagrangianConfig"}),
        (["algo=reinforce"], {"algo": "ReinforceConfig"}),
        (["collector=multi_sync"], {"collector": "MultiSyncCollectorConfig"}),
        (["safety=layer"], {"safety": "SafetyLayerConfig"}),
        (["safety=learned"], {"safety": "SafetyLayerConfig"}),
    ],
)
def test_the_app_composes_onto_the_schemas(overrides: list[str], types: dict[str, str]) -> None:
    cfg = _compose(overrides)
    assert OmegaConf.get_type(cfg) is schema.TrainConfig
    for group, name in types.items():
        assert OmegaConf.get_type(cfg[group]).__name__ == name
    assert OmegaConf.get_type(cfg.algo) is ALGORITHMS[cfg.algo.name].config_class
    validate(cfg)


def test_iddpg_pins_its_independent_critic_and_the_command_line_still_wins() -> None:
    assert _compose(["algo=iddpg"]).critic.kind == "independent"
    cfg = _compose(["algo=iddpg", "critic=centralized"])
    with pytest.raises(ConfigError, match="algo=iddpg .* needs critic=independent"):
        validate(cfg)


def test_knn_presets_set_k() -> None:
    assert _compose(["critic=knn_k1"]).critic.k == 1
    cfg = _compose(["critic=knn_k2", "env.n_agents=5"])
    assert (cfg.critic.kind, cfg.critic.k) == ("knn", 2)
    validate(cfg)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("collector.total_frames=abc", "collector.total_frames"),
        ("algo.gamma=high", "algo.gamma"),
        ("critic.num_cells=wide", "critic.num_cells"),
        ("progress_bar=maybe", "progress_bar"),
        ("algo.tua=0.1", "algo.tua"),  # a key a closed group does not have
    ],
)
def test_a_value_of_the_wrong_type_fails_while_composing_naming_the_key(
    override: str, key: str
) -> None:
    with pytest.raises(ConfigCompositionException, match=key.replace(".", r"\.")):
        _compose([override])


def test_open_groups_take_the_parameters_of_their_kind() -> None:
    cfg = _compose(["env=tag_5v3", "exploration=ou", "critic=knn", "+env.n_agent_radius=3"])
    assert (cfg.env.n_pursuers, cfg.exploration.theta, cfg.critic.k) == (5, 0.15, 1)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["critic.kind=foo"],
            "critic.kind='foo' is unknown; known: ['centralized', 'independent', 'knn']",
        ),
        (
            ["algo.name=ppo"],
            "algo.name='ppo' is unknown; known: ['iddpg', 'maddpg', 'maddpg_lagrangian', 'reinforce']",
        ),
        (["exploration.kind=boltzmann"], "exploration.kind='boltzmann' is unknown; known: "),
        (["env.scenario=spread"], "env.scenario='spread' is unknown; known: "),
        (
            ["env.group_map=pairs"],
            "env.group_map='pairs' is unknown; known: ['teams', 'all_in_one']",
        ),
        (
            ["env.action_format=torque"],
            "env.action_format='torque' is unknown; known: ['force', 'mpe']",
        ),
        (["logger.backend=wandb"], "logger.backend='wandb' is unknown; known: "),
        (
            ["collector.kind=async"],
            "collector.kind='async' is unknown; known: ['sync', 'multi_sync']",
        ),
        (["buffer.storage=disk"], "buffer.storage='disk' is unknown; known: ['memory', 'memmap']"),
        (["algo.others_actions=mean"], "algo.others_actions='mean' is unknown; known: "),
        (["safety=layer", "safety.model=exact"], "safety.model='exact' is unknown; known: "),
        (["safety=layer", "algo.critic_action=raw"], "algo.critic_action='raw' is unknown"),
        (
            ["safety=layer", "safety.pretrain.hold=0"],
            "safety.pretrain.hold must be a positive integer, got 0",
        ),
        (
            ["safety=layer", "safety.pretrain.behaviour=expert"],
            "safety.pretrain.behaviour='expert'",
        ),
        (["+critic.k=2"], "critic.k: not a parameter of critic=centralized, which takes "),
        (["critic=knn", "critic.num_cell=[8]"], "critic.num_cell: not a parameter of critic=knn"),
        (["collector.total_frames=0"], "collector.total_frames must be a positive number, got 0"),
        (["buffer.batch_size=-1"], "buffer.batch_size must be a positive number, got -1"),
        (["algo.lr_actor=0"], "algo.lr_actor must be a positive number"),
        (["algo.gamma=1.5"], "algo.gamma=1.5 must be in (0, 1]"),
        (["algo.tau=0"], "algo.tau=0.0 must be in (0, 1]"),
        (["algo=reinforce", "algo.lmbda=-0.5"], "algo.lmbda=-0.5 must be in [0, 1]"),
        (
            ["safety=layer", "algo.correction_penalty=-1"],
            "algo.correction_penalty=-1.0 must be at least 0",
        ),
        (
            ["collector=multi_sync", "collector.num_workers=0"],
            "collector.num_workers must be a positive integer",
        ),
        (["critic=knn", "critic.k=3"], "critic.k=3 must satisfy 1 <= k < env.n_agents=3"),
        (
            ["collector.frames_per_batch=1001"],
            "collector.frames_per_batch=1001 must be a multiple of env.num_envs=50",
        ),
        (["algo=reinforce", "exploration=gaussian"], "algo=reinforce explores by sampling"),
    ],
)
def test_a_bad_value_fails_in_one_line_naming_the_key(overrides: list[str], message: str) -> None:
    with pytest.raises(ConfigError) as raised:
        validate(_compose(overrides))
    assert str(raised.value).startswith(message)
    assert "\n" not in str(raised.value)


def test_a_config_composed_without_the_schema_is_checked_the_same() -> None:
    """A checkpoint's config, or a user's own primary config: plain values, no types."""
    plain = OmegaConf.create(OmegaConf.to_container(_compose(["critic.kind=foo"])))
    assert OmegaConf.get_type(plain) is dict
    with pytest.raises(ConfigError, match=r"^critic\.kind='foo' is unknown"):
        validate(plain)
    plain = OmegaConf.create(OmegaConf.to_container(_compose()))
    plain.algo.gamma = "high"
    with pytest.raises(ConfigError, match=r"^algo\.gamma=high must be in \(0, 1\]"):
        validate(plain)
    del plain.buffer.storage  # a key older configs lack is not required
    plain.algo.gamma = 0.9
    validate(plain)


def test_a_typed_key_left_unset_is_named() -> None:
    cfg = _compose()
    cfg.critic.share_params = "???"
    with pytest.raises(ConfigError, match=r"^critic\.share_params has no value \('\?\?\?'\)"):
        validate(cfg)


def test_an_unknown_name_on_the_command_line_is_one_line(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "torchrl_safe_marl.train", "critic.kind=foo"]
    command.append(f"hydra.run.dir={tmp_path}")
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, check=False)
    assert result.returncode == 1
    expected = (
        "config error: critic.kind='foo' is unknown; known: ['centralized', 'independent', 'knn']"
    )
    assert result.stderr.strip().splitlines()[-1] == expected
    assert "Traceback" not in result.stderr
