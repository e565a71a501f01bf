"""algo=reinforce: the on-policy REINFORCE baseline through the training app."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from app_config import compose_config, learning_run, random_policy_reward, steps_of
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_safe_marl.algorithms import Reinforce
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.report import read_scalars
from torchrl_safe_marl.train import train
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.checkpoint import load_checkpoint

TINY = [
    "algo=reinforce",
    "env.num_envs=4",
    "collector.frames_per_batch=100",  # one 25-step episode of each of the 4 worlds
    "collector.total_frames=300",
    "eval.interval_frames=200",
    "eval.episodes=4",
    "checkpoint.interval_frames=200",
    "progress_bar=false",
]
LEARNING_FRAMES = 200_000
MARGIN = 12.0  # eval reward gain over the random policy that counts as learning


def test_reinforce_composes_with_its_baseline_and_no_noise() -> None:
    cfg = compose_config(["algo=reinforce"])
    assert (cfg.algo.name, cfg.critic.kind, cfg.exploration.kind) == (
        "reinforce",
        "independent",
        "none",
    )
    assert cfg.collector.init_random_frames == 0
    assert cfg.collector.frames_per_batch % (cfg.env.num_envs * cfg.env.max_steps) == 0


def test_tiny_run_logs_the_off_policy_names_and_checkpoints(tmp_path: Path) -> None:
    stats = train(compose_config(TINY, tmp_path))
    assert torch.isfinite(torch.tensor(stats["episode_reward"]))
    scalars = read_scalars(tmp_path)
    for name in ("episode_reward", "distance", "collisions", "loss_actor", "loss_value"):
        assert f"train/{name}" in scalars
    assert {"train/frames_per_s", "train/sigma", "train/updates"} <= set(scalars)
    steps, rewards = scalars["eval/episode_reward"]
    assert list(steps) == [200, 300] and rewards[-1] == pytest.approx(stats["episode_reward"])
    assert sorted(p.name for p in (tmp_path / "checkpoints").glob("checkpoint_*.pt")) == [
        "checkpoint_000000200.pt",
        "checkpoint_000000300.pt",
    ]
    state = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert steps_of(state["counters"]) == (300, 3)  # one step per batch


def test_resume_continues_networks_optimisers_and_counters(tmp_path: Path) -> None:
    first = tmp_path / "first"
    train(compose_config(TINY, first))
    before = load_checkpoint(first / "checkpoints" / "last.pt")
    second = tmp_path / "second"
    resume = f"resume={first / 'checkpoints' / 'last.pt'}"
    train(compose_config([*TINY, "collector.total_frames=400", resume], second))
    after = load_checkpoint(second / "checkpoints" / "last.pt")
    assert steps_of(after["counters"]) == (400, 4)
    assert after["counters"]["cost"] >= before["counters"]["cost"]  # the cost paid goes on
    assert (first / "checkpoints" / "checkpoint_000000300.pt").is_file()
    # one more Adam step on the restored state, not a fresh start
    for name in ("actor", "critic"):
        steps = {float(s["step"]) for s in after["optimizers"][name]["state"].values()}
        assert steps == {4.0}
    moved = max(
        (after["loss"][key] - value).abs().max().item()
        for key, value in before["loss"].items()
        if value.is_floating_point()
    )
    assert 0 < moved < 0.1


def test_evaluate_app_reads_a_reinforce_checkpoint(tmp_path: Path) -> None:
    from torchrl_safe_marl import evaluate as evaluate_app

    train(compose_config(TINY, tmp_path))
    results = evaluate_app.main(
        [f"checkpoint={tmp_path}", "episodes=4", "plots=1", f"out={tmp_path / 'eval'}"]
    )
    assert set(results) >= {"checkpoint", "random"}
    assert torch.isfinite(torch.tensor(results["checkpoint"]["episode_reward"]))
    assert results["checkpoint"]["episode_reward"] != results["random"]["episode_reward"]
    assert (tmp_path / "eval" / "trajectory_0.png").is_file()
    with pytest.raises(SystemExit, match="reinforce checkpoint has no target actor"):
        evaluate_app.main([f"checkpoint={tmp_path}", "actor=target", "plots=0"])


def test_evaluation_is_deterministic_and_collection_samples() -> None:
    cfg = compose_config(TINY)
    env = builders.build_env(cfg, seed=0)
    actor = Reinforce(cfg, env).actor
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        first = actor(td.clone())["agents", "action"]
        second = actor(td.clone())["agents", "action"]
    assert torch.equal(first, second)
    with set_exploration_type(ExplorationType.RANDOM):
        sampled = actor(td.clone())["agents", "action"]
    assert not torch.allclose(first, sampled)
    assert sampled.abs().max() <= 1.0


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["critic=centralized"], "critic=independent"),
        (["critic=knn"], "critic=independent"),
        (["exploration=gaussian"], "exploration=none"),
        (["safety=layer"], "safety=off"),
        (["collector.init_random_frames=100"], "collector.init_random_frames=0"),
        (["collector.frames_per_batch=40"], "collector.frames_per_batch=40"),
        (["algo.lmbda=1.5"], "algo.lmbda"),
    ],
)
def test_options_without_meaning_for_reinforce_fail_naming_the_key(
    overrides: list[str], message: str, tmp_path: Path
) -> None:
    with pytest.raises(ConfigError, match=message):
        train(compose_config([*TINY, *overrides], tmp_path))


@pytest.mark.slow
def test_reinforce_beats_the_random_policy_on_navigation(tmp_path: Path) -> None:
    cfg = compose_config(["algo=reinforce", *learning_run(LEARNING_FRAMES)], tmp_path)
    trained = train(cfg)["episode_reward"]
    baseline = random_policy_reward(cfg)
    assert trained > baseline + MARGIN, f"trained {trained:.1f} vs random {baseline:.1f}"
