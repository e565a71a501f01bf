"""Episode metrics of collected batches (torchrl_safe_marl.training.metrics)."""

from __future__ import annotations

import pytest
import torch
from app_config import compose_config

from torchrl_safe_marl.envs import make_env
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


def test_chasing_in_one_group_reports_each_teams_reward() -> None:
    """3 v 1 in one group: the pursuers' and the evader's rewards add up to the total."""
    cfg = compose_config(["env=tag_3v1", "env.num_envs=8"])
    env = builders.build_env(cfg, seed=0)
    teams = builders.agents_of(env).teams
    assert teams == {"adversary": slice(0, 3), "agent": slice(3, 4)}
    torch.manual_seed(0)
    batch = env.rollout(
        cfg.env.max_steps,
        lambda td: td.update(env.full_action_spec.rand()),
        break_when_any_done=False,
    )
    summaries = completed_episodes(batch, "agents", teams)
    reward = batch["next", "agents", "reward"]  # [B, T, N, 1]
    torch.testing.assert_close(
        summaries["adversary_episode_reward"], reward[:, :, :3].sum((1, 2, 3))
    )
    torch.testing.assert_close(summaries["agent_episode_reward"], reward[:, :, 3:].sum((1, 2, 3)))
    torch.testing.assert_close(
        summaries["adversary_episode_reward"] + summaries["agent_episode_reward"],
        summaries["episode_reward"],
    )
    assert "adversary_episode_reward" not in completed_episodes(batch, "agents")


def test_teams_of_a_group_are_slices_of_its_own_agent_axis() -> None:
    env = make_env({"scenario": "tag", "num_envs": 2, "n_pursuers": 2, "n_evaders": 3})
    assert env.teams_of("adversary") == {"adversary": slice(0, 2)}
    assert env.teams_of("agent") == {"agent": slice(0, 3)}
    with pytest.raises(KeyError, match="agents"):
        env.teams_of("agents")
    nav = make_env({"scenario": "navigation", "num_envs": 2, "group_map": "all_in_one"})
    assert nav.teams_of("agents") == {"agents": slice(0, 3)}
