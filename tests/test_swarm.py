"""The swarm scenario: constant density, goals within reach, per-agent metrics, bad values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from app_config import TINY_RUN, compose_config
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl import evaluate
from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.envs.scenarios import make_scenario
from torchrl_safe_marl.envs.scenarios.swarm import arena_side
from torchrl_safe_marl.safety.projection import qp_projection
from torchrl_safe_marl.train import train


def _reset(n_agents: int, num_envs: int = 16, seed: int = 0, **options):
    scenario = make_scenario("swarm", n_agents=n_agents, **options)
    world = scenario.make_world(num_envs)
    scenario.reset_world(world, np.arange(num_envs), np.random.default_rng(seed))
    return scenario, world


@pytest.mark.parametrize(("n_agents", "density"), [(8, 0.5), (64, 2.0), (1024, 0.5), (256, 8.0)])
def test_the_arena_side_holds_n_agents_at_the_density(n_agents: int, density: float) -> None:
    side = arena_side(n_agents, density)
    assert side**2 * density == pytest.approx(n_agents)
    scenario, world = _reset(n_agents, num_envs=2, density=density)
    positions = np.concatenate([world.agent_pos, scenario.goals(world)], axis=1)
    assert np.abs(positions).max() <= side / 2
    assert np.abs(positions).max() > 0.45 * side  # the whole arena is used


def test_the_default_arena_is_gcbf_plus_four_by_four_square_of_eight_agents() -> None:
    scenario = make_scenario("swarm")
    assert scenario.n_agents == 8 and scenario.side == pytest.approx(4.0)


def test_goals_lie_within_max_travel_of_their_starts_on_each_axis() -> None:
    scenario, world = _reset(256, num_envs=4, density=0.5, max_travel=2.0)
    travel = np.abs(scenario.goals(world) - world.agent_pos)
    assert travel.max() <= 2.0 and travel.max() > 1.5


def test_starts_and_goals_are_at_least_min_separation_apart() -> None:
    scenario, world = _reset(256, num_envs=4, density=8.0)
    for points in (world.agent_pos, scenario.goals(world)):
        distance = np.linalg.norm(points[:, :, None] - points[:, None], axis=-1)
        distance[:, np.arange(256), np.arange(256)] = np.inf
        assert distance.min() >= 0.2


def test_the_observation_size_does_not_depend_on_n() -> None:
    sizes = {
        _reset(n, num_envs=1)[0].observation(_reset(n, num_envs=1)[1]).shape[-1] for n in (8, 300)
    }
    assert len(sizes) == 1


def test_the_env_publishes_each_agents_goal_and_passes_the_spec_check() -> None:
    env = ParticleEnv("swarm", num_envs=3, n_agents=8, seed=0)
    check_env_specs(env)
    td = env.reset()
    goal = td["agents", "goal"]
    assert goal.shape == (3, 8, 2)
    np.testing.assert_allclose(goal.numpy(), td["entity_position"][:, :8].numpy())


def test_reached_is_set_for_exactly_the_agents_within_goal_radius() -> None:
    scenario, world = _reset(8, num_envs=1)
    goals = scenario.goals(world)
    world.pos[0, :8] = goals[0] + np.array([[0.0, 0.05]] * 4 + [[0.2, 0.0]] * 4)
    world.state_changed()
    info = scenario.info(world)
    np.testing.assert_array_equal(info["reached"][0], [1, 1, 1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(info["success"], info["reached"])


def test_reward_pays_progress_and_reaching_and_charges_collisions() -> None:
    scenario, world = _reset(8, num_envs=1)
    scenario.after_step(world)  # the distances of this state become the previous ones
    goals = scenario.goals(world).copy()
    before = scenario.target_distance(world).copy()
    world.pos[0, 0] = goals[0, 0]  # agent 0 jumps onto its goal
    world.pos[0, 2] = world.pos[0, 1] + [0.05, 0.0]  # agents 1 and 2 overlap
    world.state_changed()
    scenario.after_step(world)
    reward = scenario.reward(world)[0]
    progress = before[0] - scenario.target_distance(world)[0]
    assert reward[0] == pytest.approx(10.0 * progress[0] + 0.1)
    assert reward[1] == pytest.approx(10.0 * progress[1] - 1.0)


@pytest.mark.parametrize(
    ("option", "value"),
    [("density", 0.0), ("density", -1.0), ("density", float("nan")), ("max_travel", 0.0),
     ("max_travel", "far")],
)  # fmt: skip
def test_a_bad_density_or_max_travel_fails_in_one_line_naming_it(option: str, value) -> None:
    with pytest.raises(ValueError, match=f"^{option} must be a positive number, got") as error:
        make_scenario("swarm", **{option: value})
    assert "\n" not in str(error.value)


@pytest.mark.usefixtures("single_thread")
def test_a_swarm_checkpoint_trained_at_8_agents_is_evaluated_at_128(tmp_path: Path) -> None:
    tiny = [
        *TINY_RUN, "env=swarm", "safety=layer", "algo.residual=true", "critic=knn", "critic.k=3",
        "collector.total_frames=200", "logger=none", "env.max_steps=40",
    ]  # fmt: skip
    train(compose_config(tiny, tmp_path))
    options = ["episodes=2", "plots=0", "env.n_agents=128", "env.density=2"]
    results = evaluate.main([f"checkpoint={tmp_path}", *options])
    for policy in ("checkpoint", "scripted"):  # trees find the neighbours of 128 agents
        assert {"safety_rate", "reach_rate", "success_rate"} <= set(results[policy])
        assert all(np.isfinite(value) for value in results[policy].values())


def _pair_in_near_contact(margin: float):
    """Two swarm agents whose pair constraint sits at its tightened threshold ``−margin``,
    agent 0 drifting away from agent 1 (so the closest point of their coasting path is
    its start, ``σ = d``: the smallest jacobian a swarm constraint has), and agent 0's
    proposal pushing at full force towards agent 1."""
    scenario, world = _reset(2, num_envs=1, num_agent_neighbors=1)
    gap, drift = 0.1 + margin, -0.01  # the next positions' distance: c = 0.1 − gap = −margin
    world.pos[0, :2] = [[0.0, 0.0], [gap + drift * world.dt, 0.0]]
    world.vel[0, :2] = [[drift, 0.0], [0.0, 0.0]]
    world.state_changed()
    constraints = scenario.constraints(world)
    value = torch.as_tensor(constraints.value[0, :1, :1], dtype=torch.float64)  # [1, 1]
    jacobian = torch.as_tensor(constraints.jacobian[0, :1, :1], dtype=torch.float64)  # [1, 1, 2]
    return value, jacobian, torch.tensor([[1.0, 0.0]], dtype=torch.float64)


def test_the_swarm_experiments_slack_penalty_is_exact_at_the_swarms_jacobian_scale() -> None:
    """The soft layer equals the hard one only while ρ exceeds the hard multipliers
    (an exact penalty); a swarm constraint in near contact moves by only
    ``d·dt²·accel/(m·d)`` = 0.0018 per unit of action, so a full correction needs
    λ ≈ 555: at the default ρ = 100 the layer corrected 0.18 of the action and let a
    dense crowd graze (docs/results.md, "Swarms of 1,024")."""
    cfg = compose_config(["+experiment=swarm_scaling"])
    margin, rho = cfg.safety.margin, cfg.safety.rho
    value, jacobian, proposal = _pair_in_near_contact(margin)
    assert value.item() == pytest.approx(-margin, abs=1e-9)
    assert jacobian.norm().item() == pytest.approx(0.03**2 * 2.0, rel=1e-6)  # σ = d, m = 1

    def project(**options) -> torch.Tensor:
        return qp_projection(proposal, value, jacobian, -margin, **options).action

    hard = project(soft=False)
    assert (value + (jacobian * hard[:, None]).sum(-1)).item() <= -margin + 1e-9
    torch.testing.assert_close(project(soft=True, rho=rho), hard, atol=1e-6, rtol=0)
    lazy = project(soft=True, rho=100.0)  # conf/safety/layer.yaml's default
    assert (lazy - proposal).norm().item() == pytest.approx(
        100.0 * jacobian.norm().item(), rel=1e-3
    )


def test_the_deployment_table_flies_the_layer_the_swarm_experiment_trains_with() -> None:
    from benchmarks.swarm_scaling import LAYER

    cfg = compose_config(["+experiment=swarm_scaling"])
    assert LAYER["swarm"] == {"margin": cfg.safety.margin, "rho": cfg.safety.rho}
