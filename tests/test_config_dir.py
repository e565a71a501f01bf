"""Where the app finds its config: the installed package's copy, else the repository's."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

from omegaconf import OmegaConf

import torchrl_safe_marl
from torchrl_safe_marl import config_dir

ROOT = Path(__file__).resolve().parents[1]


def _module_at(package_dir: Path):
    """``config_dir.py`` loaded as if installed in ``package_dir``."""
    package_dir.mkdir(parents=True, exist_ok=True)
    path = package_dir / "config_dir.py"
    shutil.copy(config_dir.__file__, path)
    spec = importlib.util.spec_from_file_location(f"config_dir_at_{package_dir.name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_source_checkout_reads_the_repositorys_conf() -> None:
    assert Path(torchrl_safe_marl.__file__).resolve().parent.parent == ROOT
    assert config_dir.config_dir() == ROOT / "conf"
    assert Path(config_dir.CONFIG_PATH).is_absolute()
    assert Path(config_dir.CONFIG_PATH) == ROOT / "conf"


def test_an_installed_package_reads_its_own_copy(tmp_path: Path) -> None:
    site = tmp_path / "site-packages" / "torchrl_safe_marl"
    (site / "conf").mkdir(parents=True)
    (site / "conf" / "config.yaml").write_text("seed: 0\n")
    (tmp_path / "site-packages" / "conf").mkdir()  # what config_path="../conf" looked for
    module = _module_at(site)
    assert module.config_dir() == site / "conf"
    assert Path(module.CONFIG_PATH) == site / "conf"


def test_without_any_config_the_installed_location_is_named(tmp_path: Path) -> None:
    module = _module_at(tmp_path / "site-packages" / "torchrl_safe_marl")
    assert module.config_dir() == tmp_path / "site-packages" / "torchrl_safe_marl" / "conf"


def test_compose_option_applies_the_options_defaults_and_gives_plain_values() -> None:
    layer = config_dir.compose_option("safety", "layer")
    assert "defaults" not in layer
    assert OmegaConf.get_type(layer) is dict
    assert (layer.enabled, layer.model) == (True, "analytic")
    assert layer.pretrain.behaviour == "random"
    learned = config_dir.compose_option("safety", "learned")
    assert (learned.model, learned.solver) == ("learned", layer.solver)
