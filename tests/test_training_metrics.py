"""Episode metrics of collected batches (torchrl_safe_marl.training.metrics)."""

from __future__ import annotations

import pytest
import torch
from app_config import compose_config

from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.metrics import completed_episodes, mean_of


def test_mean_of_counts_the_episodes_and_is_empty_without_any() -> None:
    summaries = {"collisions": torch.tensor([1.0, 2.0, 6.0]), "length": torch.full((3,), 25.0)}
    assert mean_of(summaries) == {"collisions": 3.0, "length": 25.0, "episodes": 3.0}
    assert mean_of({"collisions": torch.zeros(0), "length": torch.zeros(0)}) == {}


def test_mean_collisions_times_episodes_is_the_batch_total() -> None:
    """Two full episodes per world: the batch's per-step collisions all belong to them."""
    cfg = compose_config(["env=obstacles", "env.num_envs=6"])
    env = builders.build_env(cfg, seed=0)
    torch.manual_seed(0)
    batch = env.rollout(
        2 * cfg.env.max_steps,
        lambda td: td.update(env.full_action_spec.rand()),
        break_when_any_done=False,
    )
    stats = mean_of(completed_episodes(batch, "agents"))
    total = batch["next", "agents", "info", "collisions"].sum().item()
    assert stats["episodes"] == 12
    assert total > 0
    assert stats["collisions"] * stats["episodes"] == pytest.approx(total)
