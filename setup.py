"""Packaging beside ``setup.cfg`` (which holds the metadata): the wheel carries ``conf/``.

The training app's Hydra config stays at the top of the repository, ``conf/``; the
wheel ships it as the package data ``torchrl_safe_marl/conf``, where
:mod:`torchrl_safe_marl.config_dir` looks first (a source checkout or an editable
install has no such copy and reads ``conf/`` itself). Here rather than in ``setup.cfg``
because the mapped directories join the packages that ``find_packages`` discovers: a
new subpackage, or a new config group, needs no list kept by hand. Each directory of
``conf/`` is a package of its own (of YAML files only), as setuptools wants of data
directories whose names Python could import.
"""

from pathlib import Path

from setuptools import find_packages, setup

CONF = Path(__file__).resolve().parent / "conf"
CONF_PACKAGES = ["torchrl_safe_marl.conf"] + sorted(
    ".".join(("torchrl_safe_marl.conf", *path.relative_to(CONF).parts))
    for path in CONF.rglob("*")
    if path.is_dir() and any(path.glob("*.yaml"))
)

setup(
    packages=[*find_packages(include=["torchrl_safe_marl", "torchrl_safe_marl.*"]), *CONF_PACKAGES],
    package_dir={"torchrl_safe_marl.conf": "conf"},
    package_data={package: ["*.yaml"] for package in CONF_PACKAGES},
)
