"""Every study under conf/experiment and every launcher config composes (nothing runs)."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser

from torchrl_safe_marl.training.config import validate

CONF = Path(__file__).resolve().parents[1] / "conf"
EXPERIMENTS = sorted(path.stem for path in (CONF / "experiment").glob("*.yaml"))


@pytest.fixture(scope="module", autouse=True)
def _hydra():
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        yield


def _sweep_overrides(experiment: str) -> list[list[str]]:
    """Every setting of an experiment's sweep (seeds other than the first left out)."""
    cfg = compose("config", overrides=[f"+experiment={experiment}"], return_hydra_config=True)
    params = dict(cfg.hydra.sweeper.params)
    params.pop("seed", None)
    parser = OverridesParser.create()
    choices = []
    for key, value in params.items():
        override = parser.parse_overrides([f"{key}={value}"])[0]
        choices.append([f"{key}={v}" for v in override.sweep_string_iterator()])
    return [list(combo) for combo in itertools.product(*choices)]


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_setting_of_every_experiment_composes_and_validates(experiment: str) -> None:
    settings = _sweep_overrides(experiment)
    assert settings
    for setting in settings:
        cfg = compose("config", overrides=[f"+experiment={experiment}", *setting])
        validate(cfg)


@pytest.mark.parametrize(("launcher", "target"), [("local", "joblib"), ("slurm", "submitit")])
def test_launcher_configs_compose(launcher: str, target: str) -> None:
    cfg = compose(
        "config",
        overrides=[f"hydra/launcher={launcher}", "+experiment=seed003_exploration"],
        return_hydra_config=True,
    )
    assert target in cfg.hydra.launcher._target_.lower()


def test_tiny_multirun_runs_and_the_report_reads_it_back(tmp_path: Path) -> None:
    """MADDPG, independent DDPG and REINFORCE, one seed, a few hundred frames each."""
    import subprocess
    import sys

    from torchrl_safe_marl import report

    tiny = [
        "collector.total_frames=200",
        "collector.frames_per_batch=100",
        "collector.init_random_frames=0",  # reinforce, in the study, takes no random warm-up
        "env.num_envs=4",
        "buffer.size=1000",
        "buffer.batch_size=32",
        "train.updates_per_batch=1",
        "eval.interval_frames=100",
        "eval.episodes=4",
        "progress_bar=false",
    ]
    command = [
        sys.executable,
        "-m",
        "torchrl_safe_marl.train",
        "-m",
        "+experiment=seed003_maddpg_vs_ddpg",
        "seed=0",
        *tiny,
        f"hydra.sweep.dir={tmp_path}",
    ]
    subprocess.run(command, check=True, cwd=CONF.parent, capture_output=True)
    table = report.main([str(tmp_path)])
    for setting in ("maddpg", "iddpg", "reinforce"):
        assert f"algo={setting}" in table
    assert (tmp_path / "report.md").is_file() and (tmp_path / "eval_episode_reward.png").is_file()
