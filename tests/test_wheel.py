"""The wheel carries the app's config: ``pip install .`` then train from any directory."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from setuptools import find_packages

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("setup.py", "setup.cfg", "pyproject.toml", "README.md", "torchrl_safe_marl", "conf")
PIP_ENV = {"PIP_DISABLE_PIP_VERSION_CHECK": "1", "PIP_NO_INPUT": "1"}


def build_wheel(tmp: Path) -> Path:
    """The project's wheel, built from a copy of the sources (the checkout stays untouched)."""
    source = tmp / "source"
    source.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc")
            shutil.copytree(ROOT / name, source / name, ignore=ignore)
        else:
            shutil.copy(ROOT / name, source / name)
    out = tmp / "dist"
    command = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation"]
    command += ["--no-index", "--quiet", "-w", str(out), str(source)]
    subprocess.run(command, check=True, capture_output=True, env={**os.environ, **PIP_ENV})
    (wheel,) = out.glob("torchrl_safe_marl-*.whl")
    return wheel


def test_the_wheel_carries_every_config_file_and_every_subpackage(tmp_path: Path) -> None:
    names = set(zipfile.ZipFile(build_wheel(tmp_path)).namelist())
    configs = {
        f"torchrl_safe_marl/conf/{p.relative_to(ROOT / 'conf').as_posix()}"
        for p in (ROOT / "conf").rglob("*.yaml")
    }
    assert "torchrl_safe_marl/conf/config.yaml" in configs
    assert configs <= names
    assert not [name for name in names if name.startswith("conf/")]  # not a top-level `conf`
    for package in find_packages(str(ROOT), include=["torchrl_safe_marl", "torchrl_safe_marl.*"]):
        assert f"{package.replace('.', '/')}/__init__.py" in names, package


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``python`` of a new venv with the wheel installed (not editable).

    The venv sees this environment's site-packages (torch, torchrl, hydra...) through a
    ``.pth`` file written after the install, so pip never sees, or touches, the
    project's own (editable) installation; a ``.pth`` path does not run that
    site-packages' own ``.pth`` files, so the editable finder stays out.
    """
    tmp = tmp_path_factory.mktemp("wheel")
    wheel = build_wheel(tmp)
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    command = [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps"]
    command += ["--no-index", "--quiet", str(wheel)]
    subprocess.run(command, check=True, capture_output=True, env={**os.environ, **PIP_ENV})
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (Path(purelib) / "project_site_packages.pth").write_text("\n".join(sorted(ours)) + "\n")
    return python


def _run(python: Path, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "HYDRA_FULL_ERROR")}
    return subprocess.run(
        [str(python), *args], cwd=cwd, env=env, capture_output=True, text=True, check=False
    )


@pytest.mark.slow
def test_installed_app_trains_from_another_directory_with_a_users_own_configs(
    installed: Path, tmp_path: Path
) -> None:
    where = _run(
        installed,
        ["-c", "import torchrl_safe_marl.config_dir as c; print(c.CONFIG_PATH)"],
        tmp_path,
    )
    assert where.returncode == 0, where.stderr
    config = Path(where.stdout.strip())
    assert (
        ROOT not in config.parents and config.name == "conf" and (config / "config.yaml").is_file()
    )

    mine = tmp_path / "my_conf"
    (mine / "experiment").mkdir(parents=True)
    (mine / "env").mkdir()
    (mine / "env" / "small_navigation.yaml").write_text(
        "defaults:\n  - navigation\n  - _self_\nnum_envs: 10\n"
    )
    (mine / "experiment" / "tiny.yaml").write_text(
        "# @package _global_\n"
        "defaults:\n  - override /env: small_navigation\n  - override /logger: none\n"
        "collector: {total_frames: 2000, frames_per_batch: 500, init_random_frames: 500}\n"
        "buffer: {size: 5000, batch_size: 64}\n"
        "train: {updates_per_batch: 2}\n"
        "eval: {interval_frames: 1000000, episodes: 2}\n"
        "checkpoint: {interval_frames: 1000000}\n"
        "progress_bar: false\n"
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    run_dir = tmp_path / "run"
    args = ["-m", "torchrl_safe_marl.train", f"--config-dir={mine}", "+experiment=tiny"]
    result = _run(installed, [*args, "seed=1", f"hydra.run.dir={run_dir}"], elsewhere)
    assert result.returncode == 0, result.stderr[-3000:]
    assert sorted((run_dir / "checkpoints").glob("*.pt")), list(run_dir.rglob("*"))
    composed = (run_dir / ".hydra" / "config.yaml").read_text()
    assert "num_envs: 10" in composed and "total_frames: 2000" in composed

    bad = _run(
        installed, [*args, "critic.kind=foo", f"hydra.run.dir={tmp_path / 'bad'}"], elsewhere
    )
    assert bad.returncode == 1
    assert (
        bad.stderr.strip().splitlines()[-1].startswith("config error: critic.kind='foo' is unknown")
    )
