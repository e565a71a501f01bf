"""A short MADDPG run learns: its deterministic policy beats the random policy clearly."""

from __future__ import annotations

from pathlib import Path

from app_config import compose_config, learning_run, random_policy_reward

from torchrl_safe_marl.train import train

FRAMES = 100_000
MARGIN = 15.0  # eval reward gain over the random policy that counts as learning


def test_short_maddpg_run_beats_the_random_policy_on_navigation(tmp_path: Path) -> None:
    cfg = compose_config(learning_run(FRAMES), tmp_path)
    trained = train(cfg)["episode_reward"]
    baseline = random_policy_reward(cfg)
    assert trained > baseline + MARGIN, f"trained {trained:.1f} vs random {baseline:.1f}"


SPEAKER_LISTENER_FRAMES = 30_000


def test_short_maddpg_run_beats_the_random_policy_on_speaker_listener(tmp_path: Path) -> None:
    """Two groups of different sizes (the speaker says 3 values, the listener moves)
    trained together: the listener learns at least to head for the landmarks."""
    cfg = compose_config(["env=speaker_listener", *learning_run(SPEAKER_LISTENER_FRAMES)], tmp_path)
    trained = train(cfg)["episode_reward"]
    baseline = random_policy_reward(cfg)
    assert trained > baseline + MARGIN, f"trained {trained:.1f} vs random {baseline:.1f}"
