"""``evaluate`` on other worlds than the one a policy trained in (``env.*`` overrides)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from app_config import compose_config

from torchrl_safe_marl import evaluate
from torchrl_safe_marl.train import train

pytestmark = pytest.mark.usefixtures("single_thread")

TINY = [
    "collector.total_frames=200",
    "collector.frames_per_batch=100",
    "collector.init_random_frames=100",
    "env.num_envs=4",
    "buffer.batch_size=32",
    "buffer.size=1000",
    "train.updates_per_batch=1",
    "eval.episodes=2",
    "progress_bar=false",
    "logger=none",
]
LOCAL = ["env.num_agent_neighbors=2", "env.num_landmark_neighbors=2"]


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Path:
    """A tiny MADDPG run at N = 3 whose observation does not grow with N."""
    run_dir = tmp_path_factory.mktemp("local_run")
    train(compose_config([*TINY, *LOCAL], run_dir))
    return run_dir


def test_a_policy_with_local_observations_is_evaluated_with_more_agents(local_run: Path):
    results = evaluate.main([f"checkpoint={local_run}", "episodes=3", "plots=0", "env.n_agents=5"])
    assert torch.isfinite(torch.tensor(results["checkpoint"]["episode_reward"]))
    trained = evaluate.main([f"checkpoint={local_run}", "episodes=3", "plots=0"])
    assert results["checkpoint"]["episode_reward"] != trained["checkpoint"]["episode_reward"]


def test_one_episode_reports_no_spread_rather_than_nan(local_run: Path):
    results = evaluate.main([f"checkpoint={local_run}", "episodes=1", "plots=0"])
    for policy, values in results.items():
        assert "episode_reward_std" not in values, policy
        assert all(value == value for value in values.values()), (policy, values)
    spread = evaluate.main([f"checkpoint={local_run}", "episodes=2", "plots=0"])
    assert spread["checkpoint"]["episode_reward_std"] >= 0


def test_a_world_the_networks_cannot_read_is_one_line_naming_the_override(tmp_path: Path):
    train(compose_config(TINY, tmp_path))  # the full observation: its size grows with N
    with pytest.raises(SystemExit, match=r"do not fit the world of \{'env': \{'n_agents': 5\}\}"):
        evaluate.main([f"checkpoint={tmp_path}", "plots=0", "env.n_agents=5"])


def test_an_unknown_env_parameter_is_a_config_error_naming_it(local_run: Path):
    with pytest.raises(SystemExit, match=r"config error: env: .*\['bogus'\]"):
        evaluate.main([f"checkpoint={local_run}", "plots=0", "env.bogus=1"])


def test_an_option_outside_the_world_is_refused_naming_it(local_run: Path):
    with pytest.raises(SystemExit, match=r"unknown option\(s\) \['algo'\]"):
        evaluate.main([f"checkpoint={local_run}", "algo.lr_actor=1"])


def test_safety_overrides_reach_the_layer_a_policy_is_tested_behind(
    local_run: Path, monkeypatch: pytest.MonkeyPatch
):
    built = []
    build_safety = evaluate.builders.build_safety

    def recording(cfg, env, *args, **kwargs):
        built.append(cfg.safety)
        return build_safety(cfg, env, *args, **kwargs)

    monkeypatch.setattr(evaluate.builders, "build_safety", recording)
    options = ["episodes=2", "plots=0", "layer=analytic"]
    evaluate.main([f"checkpoint={local_run}", *options, "safety.iterations=2"])
    assert [(layer.model, layer.iterations) for layer in built[-1:]] == [("analytic", 2)]
    with pytest.raises(SystemExit, match=r"config error: .*iterations"):
        evaluate.main([f"checkpoint={local_run}", *options, "safety.iterations=0"])
