"""Transitions of a held command, ``(o_t, a_t, c_t, c_{t+H})``, and the fit on them (``hold``)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.safety.pretrain import collect_transitions, fit_constraint_model
from torchrl_safe_marl.safety.transitions import _Held, _windows

pytestmark = pytest.mark.usefixtures("single_thread")


def _synthetic_rollout(worlds: int, steps: int) -> TensorDict:
    """A rollout ``[worlds, steps]`` whose constraint at step ``t`` is ``t`` (+100 per
    world) and whose next one is ``t + 1``: a window's next value names its last step."""
    t = torch.arange(steps, dtype=torch.float32) + 100 * torch.arange(worlds).unsqueeze(-1)
    constraint = t[..., None, None].expand(worlds, steps, 2, 1)  # [B, T, N, K]
    return TensorDict(
        {
            ("agents", "observation"): constraint.clone(),
            ("agents", "action"): constraint.expand(worlds, steps, 2, 2).clone(),
            ("agents", "constraint"): constraint.clone(),
            ("next", "agents", "constraint"): constraint + 1,
            ("next", "done"): torch.zeros(worlds, steps, 1, dtype=torch.bool),
        },
        [worlds, steps],
    )


def test_windows_span_hold_steps_from_each_start():
    rollout = _synthetic_rollout(worlds=2, steps=7)
    windows = _windows(rollout, 3)  # starts 0 and 3 (a window from 6 would end past 7)
    assert windows.shape == (4,)
    start = windows["agents", "constraint"][:, 0, 0]
    end = windows["next", "agents", "constraint"][:, 0, 0]
    torch.testing.assert_close(start, torch.tensor([0.0, 3.0, 100.0, 103.0]))
    torch.testing.assert_close(end, start + 3)  # c_{t+H}, not c_{t+1}


def test_windows_with_a_reset_inside_are_dropped_but_not_one_ending_in_done():
    rollout = _synthetic_rollout(worlds=2, steps=6)
    rollout["next", "done"][0, 1] = True  # world 0: a reset inside its first window
    rollout["next", "done"][1, 2] = True  # world 1: done at the first window's last step
    windows = _windows(rollout, 3)
    start = windows["agents", "constraint"][:, 0, 0]
    torch.testing.assert_close(start, torch.tensor([3.0, 100.0, 103.0]))


def test_held_behaviour_repeats_each_action_for_hold_steps():
    env = ParticleEnv("navigation", num_envs=2, n_agents=3, seed=0)
    held = _Held(None, env, ("agents", "action"), 3)
    torch.manual_seed(0)
    action = env.rollout(7, held, break_when_any_done=False)["agents", "action"]  # [B, T, N, A]
    for t in (1, 2):
        torch.testing.assert_close(action[:, t], action[:, 0])
    torch.testing.assert_close(action[:, 4], action[:, 3])
    assert not torch.equal(action[:, 3], action[:, 0])
    held.restart()
    assert held._calls == 0 and held._action is None


def test_collect_transitions_with_hold_gives_one_transition_a_window():
    env = ParticleEnv("navigation", num_envs=4, n_agents=3, seed=0)
    data = collect_transitions(env, num_episodes=4, steps_per_episode=10, seed=0, hold=3)
    assert data.shape == (4 * 3 * 3,)  # worlds · windows (0, 3, 6) · agents
    one_step = collect_transitions(env, num_episodes=4, steps_per_episode=10, seed=0)
    held_change = (data["next_constraint"] - data["constraint"]).abs().mean()
    step_change = (one_step["next_constraint"] - one_step["constraint"]).abs().mean()
    assert held_change > 1.5 * step_change  # three steps move the agents further than one


def test_hold_one_is_the_default_collection():
    env = ParticleEnv("navigation", num_envs=2, n_agents=2, seed=0)
    default = collect_transitions(env, num_episodes=2, steps_per_episode=5, seed=3)
    explicit = collect_transitions(env, num_episodes=2, steps_per_episode=5, seed=3, hold=1)
    assert default.shape == explicit.shape == (2 * 5 * 2,)
    for key in ("action", "constraint", "next_constraint"):
        torch.testing.assert_close(default[key], explicit[key])


def test_fit_on_held_commands_learns_the_held_effect():
    """On navigation's force-driven agents, ``g`` fitted over three held steps predicts the
    three-step change better than the one-step fit, and is the larger: a force held for
    three steps moves an agent further than one step's does."""
    env = ParticleEnv("navigation", num_envs=16, n_agents=3, seed=0)
    held = collect_transitions(env, num_episodes=64, steps_per_episode=24, seed=1, hold=3)
    one_step = collect_transitions(env, num_episodes=64, steps_per_episode=24, seed=1)
    model_held, report_held = fit_constraint_model(None, data=held, epochs=15, lr=3e-3)
    model_one, _ = fit_constraint_model(None, data=one_step, epochs=15, lr=3e-3)
    fields = ("observation", "action", "constraint", "next_constraint")
    error_held, error_one = (
        model.loss(*(held[name] for name in fields), partner_action=held["partner_action"])
        for model in (model_held, model_one)
    )
    assert error_held < 0.9 * error_one
    with torch.no_grad():
        size_held = model_held.jacobian(held["observation"]).norm(dim=-1).mean()
        size_one = model_one.jacobian(held["observation"]).norm(dim=-1).mean()
    print(float(error_held), float(error_one), float(size_held), float(size_one))
    assert size_held > 2.0 * size_one
    assert min(report_held.heldout_r2_change) > 0.1


@pytest.mark.parametrize("hold", [0, -2, 1.5, True])
def test_collect_transitions_rejects_a_bad_hold(hold):
    env = ParticleEnv("navigation", num_envs=2, n_agents=2, seed=0)
    with pytest.raises(ValueError, match="hold must be a positive integer"):
        collect_transitions(env, num_episodes=2, steps_per_episode=5, hold=hold)


def test_collect_transitions_rejects_a_hold_longer_than_a_rollout():
    env = ParticleEnv("navigation", num_envs=2, n_agents=2, seed=0)
    with pytest.raises(ValueError, match="hold=6 is longer than a rollout"):
        collect_transitions(env, num_episodes=2, steps_per_episode=5, hold=6)


def test_fit_rejects_hold_with_collected_data():
    env = ParticleEnv("navigation", num_envs=2, n_agents=2, seed=0)
    data = collect_transitions(env, num_episodes=2, steps_per_episode=6, seed=0, hold=2)
    with pytest.raises(ValueError, match="hold=2 sets how transitions are collected"):
        fit_constraint_model(None, data=data, hold=2)
    fit_constraint_model(None, data=data, epochs=1)  # hold left at 1: the data's own


def test_quadrotor_benchmark_refits_behind_the_layer_and_tabulates_every_round(
    tmp_path, monkeypatch
):
    pytest.importorskip("PyFlyt")
    import argparse

    from benchmarks import quadrotor_safety as bench

    recipe = {"policy": "fly", "random_fraction": 0.5, "hold": 2, "rounds": 1}
    monkeypatch.setitem(bench.FIT_RECIPES, "tiny", {**recipe, "round_episodes": 1})
    monkeypatch.setattr(bench, "LAYER_RECIPE", "tiny")
    monkeypatch.setitem(bench.FIT, "epochs", 1)
    layer = {"layer_rho": bench.LAYER["rho"], "layer_margin": bench.LAYER["margin"]}
    args = argparse.Namespace(duration=2.0, seed=0, fit_episodes=1, **layer)
    result = bench.fit_one(args, tmp_path, 2, "tiny")
    first, second = result["rounds"]
    assert second["num_train"] > first["num_train"]  # the round added transitions
    assert result["report"] == second
    assert bench.model_path(tmp_path, 2).exists()
    rows = bench.fit_rows({"2": {"tiny": result}})
    assert [row[2] for row in rows] == ["tiny: round 0", "tiny: round 1"]
