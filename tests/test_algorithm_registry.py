"""One place per algorithm: ``ALGORITHMS`` is the registry the config schema and checks read.

A toy algorithm registered here (its class with its config dataclass and its
``validate``, and its YAML under ``conf/algo/``) is typed, checked and validated
without a line of ``schema.py`` or ``training/config.py``.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.errors import ConfigCompositionException
from omegaconf import DictConfig, OmegaConf

from torchrl_safe_marl import schema
from torchrl_safe_marl.algorithms import ALGORITHMS, Algorithm
from torchrl_safe_marl.algorithms.config import AlgoConfig, positive
from torchrl_safe_marl.config_dir import CONFIG_PATH
from torchrl_safe_marl.envs.groups import Agents
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.training.config import validate

TOY_YAML = """\
# A toy algorithm: AlgoConfig's keys and its own temperature.
defaults:
  - optional /schema@_here_: algo_toy
  - _self_
name: toy
gamma: 0.9
lr_actor: 0.01
lr_critic: 0.01
max_grad_norm: null
share_params: true
num_cells: [8]
temperature: 1.0           # its own knob, checked by ToyConfig
"""


@dataclass
class ToyConfig(AlgoConfig):
    """``conf/algo/toy.yaml``."""

    temperature: float = positive()


class Toy(Algorithm):
    """An algorithm that is never built: its config and its check are what is tested."""

    config_class = ToyConfig
    validated: ClassVar[list[DictConfig]] = []

    @classmethod
    def validate(cls, cfg: DictConfig) -> None:
        cls.validated.append(cfg)
        if cfg.exploration.kind == "ou":
            raise ConfigError(f"algo={cfg.algo.name} needs a memoryless noise, got exploration=ou")

    @classmethod
    def replay_keys(cls, groups: dict[str, Agents]) -> list:
        return []


@pytest.fixture
def toy_conf(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """The app's ``conf/`` with ``algo/toy.yaml``, and ``Toy`` registered as ``algo=toy``."""
    conf = tmp_path / "conf"
    shutil.copytree(CONFIG_PATH, conf)
    (conf / "algo" / "toy.yaml").write_text(TOY_YAML)
    monkeypatch.setitem(ALGORITHMS, "toy", Toy)
    monkeypatch.setattr(Toy, "validated", [])
    schema.register()  # as importing the schema does, now with the toy in the registry
    yield conf
    ConfigStore.instance().repo["schema"].pop("algo_toy.yaml", None)


def _compose(conf: Path, overrides: list[str]) -> DictConfig:
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        return compose("config", overrides=["algo=toy", *overrides])


def test_a_registered_algorithm_types_its_yaml_with_its_own_config_class(toy_conf: Path) -> None:
    cfg = _compose(toy_conf, [])
    assert OmegaConf.get_type(cfg.algo) is ToyConfig
    assert cfg.algo.temperature == 1.0
    with pytest.raises(ConfigCompositionException, match=r"algo\.temprature"):
        _compose(toy_conf, ["algo.temprature=2"])  # a key its dataclass does not have
    with pytest.raises(ConfigCompositionException, match=r"algo\.temperature"):
        _compose(toy_conf, ["algo.temperature=hot"])


def test_a_registered_algorithms_field_checks_run_in_validate(toy_conf: Path) -> None:
    cfg = _compose(toy_conf, ["algo.temperature=0"])
    with pytest.raises(ConfigError, match=r"^algo\.temperature must be a positive number, got 0"):
        validate(cfg)


def test_a_registered_algorithms_validate_is_called(toy_conf: Path) -> None:
    cfg = _compose(toy_conf, [])
    validate(cfg)
    assert Toy.validated == [cfg]
    with pytest.raises(ConfigError, match=r"^algo=toy needs a memoryless noise"):
        validate(_compose(toy_conf, ["exploration=ou"]))


def test_every_registered_algorithm_has_a_config_class_and_its_yaml() -> None:
    conf = Path(CONFIG_PATH)
    for name, algorithm in ALGORITHMS.items():
        config_class = algorithm.config_class
        assert dataclasses.is_dataclass(config_class), name
        assert issubclass(config_class, AlgoConfig), name
        assert schema.schemas()[f"algo_{name}"] is config_class
        assert (conf / "algo" / f"{name}.yaml").is_file(), name
