"""Where the training app's Hydra config lives, installed or in a source checkout.

The config is the directory ``conf/`` at the top of the repository. A wheel carries it
inside the package, as ``torchrl_safe_marl/conf`` (``setup.py`` maps ``conf/`` there),
so ``pip install .`` followed by ``python -m torchrl_safe_marl.train`` works from any
directory; an editable install or a source checkout has no such copy and reads the
repository's ``conf/``. The entry points take :data:`CONFIG_PATH`::

    @hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")

(an absolute path, which Hydra uses as it is). ``--config-dir`` still adds a directory
of the user's own options (``+experiment=mine``) in front of it.

Importing this module also registers the config's schema (:mod:`torchrl_safe_marl.schema`)
in Hydra's ConfigStore, which ``conf/config.yaml`` composes with.
"""

from __future__ import annotations

from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig, OmegaConf

import torchrl_safe_marl.schema  # noqa: F401  (registers the structured configs)

PACKAGE_DIR = Path(__file__).resolve().parent
INSTALLED = PACKAGE_DIR / "conf"  # the wheel's copy
SOURCE = PACKAGE_DIR.parent / "conf"  # the repository's, in a checkout or an editable install


def config_dir() -> Path:
    """The app's config directory: the installed package's copy, else the repository's.

    Where neither holds ``config.yaml``, the installed location, so that Hydra's error
    names the directory a wheel should have carried.
    """
    for candidate in (INSTALLED, SOURCE):
        if (candidate / "config.yaml").is_file():
            return candidate
    return INSTALLED


CONFIG_PATH = str(config_dir())


def compose_option(group: str, option: str) -> DictConfig:
    """``<group>/<option>.yaml`` as the app composes it: its defaults list applied.

    For code that needs one option outside the run's own config (``evaluate.py``'s added
    safety layer is ``compose_option("safety", "layer")``); reading the file itself would
    miss its defaults list. Inside a running Hydra app (or another initialized compose
    context) that context's search path is used.
    """
    overrides = [f"{group}={option}"]
    if GlobalHydra.instance().is_initialized():
        node = compose("config", overrides=overrides)[group]
    else:
        with initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"):
            node = compose("config", overrides=overrides)[group]
    # a plain copy, as OmegaConf.load gives it: merged into another run's config, it
    # takes no types (and no struct flag) of this composition with it
    return OmegaConf.create(OmegaConf.to_container(node))
