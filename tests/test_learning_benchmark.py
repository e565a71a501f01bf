"""benchmarks/learning.py: reading a run's evaluation at the default run's length."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks import learning
from torchrl_safe_marl.report import Run


def _run(steps: list[int], rewards: list[float]) -> Run:
    scalars = {"eval/episode_reward": (np.asarray(steps), np.asarray(rewards))}
    return Run(Path("run"), "setting", 0, scalars)


def test_reward_at_reads_the_evaluation_logged_at_those_frames() -> None:
    run = _run([50, 100, 150, 150], [-40.0, -30.0, -28.0, -29.0])
    assert learning.reward_at(run, 100) == -30.0
    assert learning.reward_at(run, 150) == -28.0  # the periodic one, logged first
    assert learning.reward_at(run, None) == -29.0  # the final one


def test_reward_at_frames_never_evaluated_names_them() -> None:
    with pytest.raises(SystemExit, match="no evaluation at 120 frames"):
        learning.reward_at(_run([50, 100], [-40.0, -30.0]), 120)
