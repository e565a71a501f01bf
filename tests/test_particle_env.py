"""The TorchRL ParticleEnv: specs, batching, resets, seeding, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv, make_env


def test_navigation_env_passes_check_env_specs() -> None:
    check_env_specs(ParticleEnv("navigation", num_envs=4, n_agents=3, seed=0))


@pytest.mark.parametrize("action_format", ["force", "mpe"])
def test_env_specs_hold_for_both_action_formats(action_format: str) -> None:
    check_env_specs(ParticleEnv("navigation", num_envs=2, action_format=action_format, seed=0))


def test_episode_is_truncated_at_max_steps() -> None:
    env = ParticleEnv("navigation", num_envs=3, max_steps=7, seed=0)
    rollout = env.rollout(7, break_when_any_done=False)
    truncated = rollout["next", "truncated"].squeeze(-1)  # [B, T]
    assert truncated[:, -1].all() and not truncated[:, :-1].any()
    assert not rollout["next", "terminated"].any()
    assert rollout["next", "agents", "truncated"][:, -1].all()


def test_seeding_gives_reproducible_episodes() -> None:
    def episode(seed: int) -> torch.Tensor:
        env = ParticleEnv("navigation", num_envs=4, seed=seed)
        torch.manual_seed(0)
        return env.rollout(30, break_when_any_done=False)["next", "agents", "observation"]

    torch.testing.assert_close(episode(3), episode(3))
    assert not torch.allclose(episode(3), episode(4))


def test_reset_of_one_env_leaves_the_others_untouched() -> None:
    env = ParticleEnv("navigation", num_envs=4, seed=0)
    td = env.reset()
    for _ in range(3):
        td["agents", "action"] = env.full_action_spec["agents", "action"].rand()
        td = env.step(td)["next"]
    before = td["agents", "observation"].clone()
    reset_mask = torch.tensor([[False], [True], [False], [False]])
    after = env.reset(td.set("_reset", reset_mask))["agents", "observation"]
    torch.testing.assert_close(after[[0, 2, 3]], before[[0, 2, 3]])
    assert not torch.allclose(after[1], before[1])


def test_constraints_are_clearances_of_coasting_paths() -> None:
    """Agents at rest: the path is the point itself, ``c = r_i + r_j − ‖p_i − p_j‖``."""
    env = ParticleEnv("navigation", num_envs=16, n_agents=3, seed=0)
    td = env.reset()
    p = td["agents", "position"]  # [B, N, D]
    pair_dist = torch.cdist(p, p) + torch.eye(3) * 1e9
    nearest = pair_dist.sort(-1).values[..., :2]  # [B, N, 2]
    torch.testing.assert_close(td["agents", "constraint"], 0.3 - nearest, atol=1e-5, rtol=0)


def test_constraint_jacobian_predicts_next_constraint() -> None:
    """From rest, c(s') = c(s) + jacobianᵀa for a move towards the partner, and
    c(s) + damping · jacobianᵀa for a move away (the path's start moves, not its end),
    up to the curvature of the distance."""
    torch.manual_seed(0)
    env = ParticleEnv("navigation", num_envs=128, n_agents=2, seed=1, n_constraint_agents=1)
    td = env.reset()
    action = torch.zeros(128, 2, 2)
    action[:, 0] = env.full_action_spec["agents", "action"].rand()[:, 0] * 0.2  # small move
    partner = td["agents", "constraint_partner"][:, 0, 0]  # [B]
    td["agents", "action"] = action
    next_td = env.step(td)["next"]
    apart = td["agents", "constraint"][:, 0, 0] < -0.1  # no contact force yet
    same_partner = (next_td["agents", "constraint_partner"][:, 0, 0] == partner) & apart
    change = (td["agents", "constraint_jacobian"][:, 0, 0] * action[:, 0]).sum(-1)
    approach = change > 0
    predicted = td["agents", "constraint"][:, 0, 0] + torch.where(approach, change, 0.25 * change)
    gap = (next_td["agents", "constraint"][:, 0, 0] - predicted)[same_partner]
    assert (same_partner & approach).sum() > 20 and (same_partner & ~approach).sum() > 20
    assert gap.abs().max() < 2e-3


def test_wrongly_shaped_action_raises_naming_expected_shape() -> None:
    env = ParticleEnv("navigation", num_envs=2, n_agents=3)
    td = env.reset().set(("agents", "action"), torch.zeros(2, 3, 2))
    env.step(td)
    with pytest.raises(ValueError, match=r"\(2, 3, 2\)"):
        env._step(td.set(("agents", "action"), torch.zeros(2, 3, 5)))


def test_nan_action_raises() -> None:
    env = ParticleEnv("navigation", num_envs=2)
    td = env.reset().set(("agents", "action"), torch.full((2, 3, 2), float("nan")))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)


def test_out_of_range_actions_are_clipped() -> None:
    def positions(scale: float) -> torch.Tensor:
        env = ParticleEnv("navigation", num_envs=1, seed=0)
        td = env.reset().set(("agents", "action"), torch.ones(1, 3, 2) * scale)
        return env.step(td)["next", "agents", "velocity"]

    torch.testing.assert_close(positions(1.0), positions(100.0))


def test_unknown_scenario_lists_known_names() -> None:
    with pytest.raises(ValueError, match="known scenarios: .*navigation"):
        ParticleEnv("spread")


def test_unknown_scenario_parameter_is_named() -> None:
    with pytest.raises(ValueError, match="n_agent'"):
        make_env({"scenario": "navigation", "n_agent": 3})


def test_collector_gathers_batched_frames() -> None:
    env = ParticleEnv("navigation", num_envs=8, seed=0)
    collector = Collector(
        env,
        policy=None,
        frames_per_batch=200,
        total_frames=400,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    assert batches[0].numel() == 200
    assert batches[0]["next", "agents", "reward"].shape[-2:] == (3, 1)
    # the collector resets finished worlds: 25-step episodes, new trajectories next batch
    first, second = (batch["collector", "traj_ids"] for batch in batches)
    assert first.unique().numel() == 8 and second.min() > first.max()


def test_info_reports_coverage_distance_for_every_agent() -> None:
    env = ParticleEnv("navigation", num_envs=2, seed=0)
    td = env.reset()
    distance = td["agents", "info", "distance"]  # [B, N, 1]
    position = td["agents", "position"].numpy()
    landmarks = (
        position[:, :, None, :] + td["agents", "observation"][..., 4:10].reshape(2, 3, 3, 2).numpy()
    )
    expected = np.linalg.norm(position[:, :, None] - landmarks[:, :1], axis=-1).min(1).sum(-1)
    np.testing.assert_allclose(distance[:, 0, 0].numpy(), expected, rtol=1e-5)
    assert (distance == distance[:, :1]).all()


@pytest.mark.parametrize("scenario", ["navigation", "uav"])
def test_env_without_constraints_passes_check_env_specs(scenario: str) -> None:
    check_env_specs(ParticleEnv(scenario, num_envs=4, seed=0, constraints=False))


@pytest.mark.parametrize("scenario", ["navigation", "uav"])
def test_env_without_constraints_has_no_constraint_keys(scenario: str) -> None:
    def constraint_keys(keys) -> set:
        return {key for key in keys if isinstance(key, tuple) and key[-1].startswith("constraint")}

    env = ParticleEnv(scenario, num_envs=4, seed=0, constraints=False)
    assert not constraint_keys(env.observation_spec.keys(True, True))
    assert not constraint_keys(env.rollout(3).keys(True, True))
    with_constraints = ParticleEnv(scenario, num_envs=4, seed=0)
    assert {("agents", "constraint"), ("agents", "constraint_partner")} <= constraint_keys(
        with_constraints.observation_spec.keys(True, True)
    )


def test_env_without_constraints_never_computes_them(monkeypatch: pytest.MonkeyPatch) -> None:
    env = ParticleEnv("navigation", num_envs=4, max_steps=3, seed=0, constraints=False)

    def fail(world):
        raise AssertionError("constraints computed")

    monkeypatch.setattr(env.scenario, "constraints", fail)
    env.rollout(7, break_when_any_done=False)  # steps and resets


@pytest.mark.parametrize(
    ("scenario", "action_format"),
    [("navigation", "force"), ("navigation", "mpe"), ("uav", "force")],
)
def test_env_without_constraints_gives_the_same_episodes(scenario: str, action_format: str) -> None:
    """Same seed and actions, across a reset: every key but the constraints agrees."""

    def rollout(constraints: bool):
        env = ParticleEnv(
            scenario,
            num_envs=4,
            max_steps=10,
            seed=3,
            action_format=action_format,
            constraints=constraints,
        )
        torch.manual_seed(0)
        return env.rollout(25, break_when_any_done=False)

    with_constraints, without = rollout(True), rollout(False)
    keys = set(without.keys(True, True))
    assert keys == {
        key
        for key in with_constraints.keys(True, True)
        if not (isinstance(key, tuple) and key[-1].startswith("constraint"))
    }
    for key in keys:
        torch.testing.assert_close(
            without[key], with_constraints[key], rtol=0, atol=0, msg=str(key)
        )
    assert without["next", "truncated"].any()  # the episodes were reset


def test_make_env_passes_constraints_off() -> None:
    env = make_env({"scenario": "navigation", "num_envs": 2, "constraints": False})
    assert ("agents", "constraint") not in env.observation_spec.keys(True)


def test_step_outputs_are_not_overwritten_by_later_steps() -> None:
    """Collectors keep every step's tensordict: each step's values are new tensors."""
    env = ParticleEnv("navigation", num_envs=4, max_steps=3, seed=0)
    td = env.reset()
    kept, copies = [], []
    for _ in range(5):
        td["agents", "action"] = env.full_action_spec["agents", "action"].rand()
        step, td = env.step_and_maybe_reset(td)
        kept.append(step)
        copies.append(step.clone())
    for step, copy in zip(kept, copies):
        assert (step == copy).all()
