"""A short MADDPG run learns: its deterministic policy beats the random policy clearly."""

from __future__ import annotations

from pathlib import Path

from app_config import compose_config

from torchrl_safe_marl.train import train
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.metrics import evaluate

FRAMES = 100_000
MARGIN = 15.0  # eval reward gain over the random policy that counts as learning


def test_short_maddpg_run_beats_the_random_policy_on_navigation(tmp_path: Path) -> None:
    overrides = [
        f"collector.total_frames={FRAMES}",
        "buffer.size=100000",
        f"eval.interval_frames={FRAMES}",
        "eval.episodes=200",
        f"checkpoint.interval_frames={FRAMES}",
        "logger=none",
        "progress_bar=false",
    ]
    cfg = compose_config(overrides, tmp_path)
    trained = train(cfg)["episode_reward"]

    eval_env = builders.build_env(cfg, seed=cfg.seed + 10_000, num_envs=cfg.eval.episodes)
    action_spec = eval_env.full_action_spec

    def random_policy(td):
        return td.update(action_spec.rand())

    baseline = evaluate(eval_env, random_policy, "agents", cfg.env.max_steps)["episode_reward"]
    assert trained > baseline + MARGIN, f"trained {trained:.1f} vs random {baseline:.1f}"


SPEAKER_LISTENER_FRAMES = 30_000


def test_short_maddpg_run_beats_the_random_policy_on_speaker_listener(tmp_path: Path) -> None:
    """Two groups of different sizes (the speaker says 3 values, the listener moves)
    trained together: the listener learns at least to head for the landmarks."""
    overrides = [
        "env=speaker_listener",
        f"collector.total_frames={SPEAKER_LISTENER_FRAMES}",
        "buffer.size=30000",
        f"eval.interval_frames={SPEAKER_LISTENER_FRAMES}",
        "eval.episodes=200",
        f"checkpoint.interval_frames={SPEAKER_LISTENER_FRAMES}",
        "logger=none",
        "progress_bar=false",
    ]
    cfg = compose_config(overrides, tmp_path)
    trained = train(cfg)["episode_reward"]

    eval_env = builders.build_env(cfg, seed=cfg.seed + 10_000, num_envs=cfg.eval.episodes)
    action_spec = eval_env.full_action_spec

    def random_policy(td):
        return td.update(action_spec.rand())

    groups = list(builders.groups_of(eval_env))
    baseline = evaluate(eval_env, random_policy, dict.fromkeys(groups, {}), cfg.env.max_steps)
    assert trained > baseline["episode_reward"] + MARGIN, (
        f"trained {trained:.1f} vs random {baseline['episode_reward']:.1f}"
    )
