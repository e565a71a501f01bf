"""Episode metrics of collected batches (torchrl_safe_marl.training.metrics)."""

from __future__ import annotations

import pytest
import torch
from app_config import compose_config
from tensordict import TensorDict

from torchrl_safe_marl.envs import make_env
from torchrl_safe_marl.envs.groups import agents_of
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.metrics import completed_episodes, first_episodes, mean_of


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
    teams = agents_of(env).teams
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


def hand_built_rollout(groups: dict[str, dict[str, torch.Tensor]]) -> TensorDict:
    """A ``[B, T]`` rollout whose episodes all end at the last step, holding what
    ``episode_summaries`` reads: each group's per-step ``collisions`` ``[B, T, n]``
    (summed into ``episode_collisions`` as the env's ``EpisodeSum`` does) and, where
    given, its per-step ``reached`` ``[B, T, n]``."""
    num_envs, steps = next(iter(groups.values()))["collisions"].shape[:2]
    done = torch.zeros(num_envs, steps, 1, dtype=torch.bool)
    done[:, -1] = True
    step_count = torch.arange(1, steps + 1).expand(num_envs, steps).unsqueeze(-1)
    nxt = {"done": done, "step_count": step_count}
    for group, entries in groups.items():
        collisions = entries["collisions"].double().unsqueeze(-1)  # [B, T, n, 1]
        zeros = torch.zeros_like(collisions)
        info = {"collisions": collisions, "success": zeros}
        if "reached" in entries:
            info["reached"] = entries["reached"].double().unsqueeze(-1)
        nxt[group] = {
            "episode_reward": zeros,
            "episode_cost": collisions.cumsum(1),
            "episode_distance": zeros,
            "episode_collisions": collisions.cumsum(1),
            "info": info,
        }
    return TensorDict({"next": nxt}, batch_size=[num_envs, steps])


def test_safety_reach_and_success_rates_are_shares_of_each_episodes_agents() -> None:
    """2 worlds x 4 agents: in world 0 agent 1 collides once, in world 1 agent 2 ends
    short of its goal; every other agent is safe and ends on its goal."""
    collisions = torch.zeros(2, 3, 4)  # [B, T, n]
    collisions[0, 1, 1] = 1
    reached = torch.ones(2, 3, 4)
    reached[1, :, 2] = 0
    summaries = first_episodes(
        hand_built_rollout({"agents": {"collisions": collisions, "reached": reached}}), "agents"
    )
    torch.testing.assert_close(summaries["safety_rate"], torch.tensor([0.75, 1.0]))
    torch.testing.assert_close(summaries["reach_rate"], torch.tensor([1.0, 0.75]))
    torch.testing.assert_close(summaries["success_rate"], torch.tensor([0.75, 0.75]))
    assert mean_of(summaries)["success_rate"] == 0.75


def test_success_needs_the_same_agent_safe_and_on_its_goal() -> None:
    """One agent collides and another misses its goal: 2 of 4 have both."""
    collisions = torch.zeros(1, 3, 4)
    collisions[0, 0, 0] = 2  # two overlaps at one step: still one unsafe agent
    reached = torch.ones(1, 3, 4)
    reached[0, -1, 3] = 0
    summaries = first_episodes(
        hand_built_rollout({"agents": {"collisions": collisions, "reached": reached}}), "agents"
    )
    assert summaries["safety_rate"].item() == 0.75
    assert summaries["reach_rate"].item() == 0.75
    assert summaries["success_rate"].item() == 0.5


def test_reaching_counts_at_the_episodes_end_not_on_the_way() -> None:
    reached = torch.zeros(1, 3, 2)
    reached[0, 1, 0] = 1  # on its goal at the middle step, left it by the end
    reached[0, 2, 1] = 1
    rollout = hand_built_rollout(
        {"agents": {"collisions": torch.zeros(1, 3, 2), "reached": reached}}
    )
    assert first_episodes(rollout, "agents")["reach_rate"].item() == 0.5


def test_without_reached_only_the_safety_rate_is_reported() -> None:
    collisions = torch.zeros(2, 3, 4)
    collisions[1, 2, 0] = 1
    summaries = first_episodes(hand_built_rollout({"agents": {"collisions": collisions}}), "agents")
    torch.testing.assert_close(summaries["safety_rate"], torch.tensor([1.0, 0.75]))
    assert "reach_rate" not in summaries and "success_rate" not in summaries


def test_rates_of_several_groups_are_over_every_agent_of_every_group() -> None:
    """Groups of 2 and 3 agents: one unsafe agent in each, one short of its goal."""
    collisions_a, collisions_b = torch.zeros(1, 3, 2), torch.zeros(1, 3, 3)
    collisions_a[0, 0, 0] = collisions_b[0, 2, 1] = 1
    reached_a, reached_b = torch.ones(1, 3, 2), torch.ones(1, 3, 3)
    reached_b[0, :, 1] = 0  # the unsafe agent of group b also misses
    rollout = hand_built_rollout(
        {
            "a": {"collisions": collisions_a, "reached": reached_a},
            "b": {"collisions": collisions_b, "reached": reached_b},
        }
    )
    summaries = first_episodes(rollout, {"a": {}, "b": {}})
    assert summaries["safety_rate"].item() == pytest.approx(3 / 5)
    assert summaries["reach_rate"].item() == pytest.approx(4 / 5)
    assert summaries["success_rate"].item() == pytest.approx(3 / 5)


def test_reach_rate_is_over_the_groups_whose_agents_have_goals() -> None:
    """A group without ``reached`` (e.g. a speaker) counts for safety only."""
    reached = torch.ones(1, 3, 2)
    reached[0, -1, 0] = 0
    collisions = torch.zeros(1, 3, 1)
    collisions[0, 0, 0] = 1
    rollout = hand_built_rollout(
        {
            "speaker": {"collisions": collisions},
            "listener": {"collisions": torch.zeros(1, 3, 2), "reached": reached},
        }
    )
    summaries = first_episodes(rollout, {"speaker": {}, "listener": {}})
    assert summaries["safety_rate"].item() == pytest.approx(2 / 3)
    assert summaries["reach_rate"].item() == summaries["success_rate"].item() == 0.5


def test_safety_rate_is_the_share_of_agents_whose_episode_had_no_collision() -> None:
    """Through the env's EpisodeSum: random actions among obstacles."""
    cfg = compose_config(["env=obstacles", "env.num_envs=6"])
    env = builders.build_env(cfg, seed=0)
    torch.manual_seed(0)
    batch = env.rollout(
        cfg.env.max_steps,
        lambda td: td.update(env.full_action_spec.rand()),
        break_when_any_done=False,
    )
    summaries = first_episodes(batch, "agents")
    per_step = batch["next", "agents", "info", "collisions"]  # [B, T, n, 1]
    expected = (per_step.sum(1) == 0).double().mean((-2, -1))
    assert 0 < expected.mean() < 1
    torch.testing.assert_close(summaries["safety_rate"], expected, check_dtype=False)
