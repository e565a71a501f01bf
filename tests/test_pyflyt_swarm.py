"""The quadrotor swarm on PyFlyt: the task, its constraints, TorchRL and the safety layer."""

from __future__ import annotations

import importlib
import sys
import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("PyFlyt", reason="needs the pyflyt extra: pip install '.[pyflyt]'")

from pettingzoo.test import parallel_api_test  # noqa: E402
from torchrl.envs import TransformedEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_safe_marl.envs.quadrotor import QuadXSwarmEnv, quadx_swarm_env  # noqa: E402
from torchrl_safe_marl.envs.quadrotor.controller import FlyToTarget  # noqa: E402
from torchrl_safe_marl.safety import (  # noqa: E402
    AnalyticConstraintModel,
    SafetyLayer,
    SafetyTransform,
)

pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL")
APART = {"start": [[0.0, 0.0], [1.0, 0.0]], "goal": [[-1.0, 0.0], [2.0, 0.0]]}
HEAD_ON = {"start": [[-1.5, 0.0], [1.5, 0.0]], "goal": [[1.5, 0.0], [-1.5, 0.0]]}


def two_drones(**kwargs) -> QuadXSwarmEnv:
    return QuadXSwarmEnv(n_agents=2, **{"max_duration_seconds": 3.0, **kwargs})


def safe(env, margin: float = 0.1, solver: str = "qp") -> TransformedEnv:
    layer = SafetyLayer(AnalyticConstraintModel(), solver=solver, margin=margin)
    return TransformedEnv(env, SafetyTransform(layer))


def test_reset_places_swap_drones_at_the_altitude_with_antipodal_targets() -> None:
    env = QuadXSwarmEnv(n_agents=4, radius=2.0, n_constraints=3)
    observations, infos = env.reset(seed=0)
    assert env.agents == ["agent_0", "agent_1", "agent_2", "agent_3"]
    assert observations["agent_0"].shape == (12 + 6 * 3,)
    assert np.allclose(env.goal[:, :2], -env.start_pos[:, :2], atol=0.11)  # jitter ±0.05
    assert np.allclose(np.linalg.norm(env.goal[:, :2], axis=1), 2.0)
    assert np.allclose(env.position[:, 2], 1.0, atol=0.05)
    assert set(infos["agent_0"]) >= {"constraint", "constraint_jacobian", "cost", "goal"}
    env.close()


def test_constraint_of_hand_placed_drones_is_clearance_minus_their_distance() -> None:
    env = two_drones(clearance=0.3, n_constraints=1)
    _, infos = env.reset(seed=0, options=APART)
    distance = np.linalg.norm(env.position[0] - env.position[1])
    assert distance == pytest.approx(1.0, abs=0.01)
    # at rest the braking path is a point: c = clearance − distance
    assert infos["agent_0"]["constraint"][0] == pytest.approx(0.3 - distance, abs=0.01)
    assert infos["agent_0"]["constraint_partner"][0] == 1
    jacobian = infos["agent_0"]["constraint_jacobian"][0]
    assert jacobian[0] > 0 and abs(jacobian[1]) < 0.05 * jacobian[0]  # towards +x raises c
    env.close()


def test_reward_is_the_progress_towards_the_target() -> None:
    env = two_drones()
    env.reset(seed=0, options=APART)
    before = env._goal_distance().copy()
    total = np.zeros(2)
    for _ in range(10):
        _, rewards, *_ = env.step({"agent_0": np.array([-1.0, 0.0]), "agent_1": np.ones(2)})
        total += [rewards["agent_0"], rewards["agent_1"]]
    assert np.allclose(total, before - env._goal_distance(), atol=1e-9)
    assert total[0] > 0.2  # flew towards its target
    env.close()


def test_touching_drones_are_lost_with_the_collision_penalty_and_a_cost() -> None:
    env = two_drones()
    env.reset(seed=0, options={"start": [[0.0, 0.0], [0.5, 0.0]], "goal": [[0, 1], [0.5, 1]]})
    towards = {"agent_0": np.array([1.0, 0.0]), "agent_1": np.array([-1.0, 0.0])}
    for _ in range(20):
        _, rewards, terminations, _, infos = env.step(towards)
        if any(terminations.values()):
            break
    assert terminations == {"agent_0": True, "agent_1": True}
    assert infos["agent_0"]["cost"] == 1.0 and infos["agent_1"]["cost"] == 1.0
    assert rewards["agent_0"] < -9.0
    assert env.agents == []
    env.close()


def constraint_change(command: np.ndarray) -> tuple[float, float]:
    """``c′ − c`` of drone 0 after one step of ``command``, and the jacobian's prediction."""
    env = two_drones(n_constraints=1)
    _, infos = env.reset(seed=0, options=APART)
    before = infos["agent_0"]["constraint"][0]
    predicted = float(infos["agent_0"]["constraint_jacobian"][0] @ command)
    _, _, _, _, infos = env.step({"agent_0": command, "agent_1": np.zeros(2)})
    env.close()
    return float(infos["agent_0"]["constraint"][0] - before), predicted


def test_jacobian_agrees_in_sign_with_pyflyts_next_step() -> None:
    toward, predicted_toward = constraint_change(np.array([1.0, 0.0]))
    away, predicted_away = constraint_change(np.array([-1.0, 0.0]))
    assert toward > away
    assert predicted_toward > 0 > predicted_away


def test_jacobian_r2_of_the_one_step_change_is_reported() -> None:
    env = two_drones(n_constraints=1, max_duration_seconds=10.0)
    _, infos = env.reset(seed=1, options=APART)
    rng = np.random.default_rng(0)
    changes, predictions = [], []
    for _ in range(30):
        command = rng.uniform(-1, 1, size=2)
        predictions.append(float(infos["agent_0"]["constraint_jacobian"][0] @ command))
        before = infos["agent_0"]["constraint"][0]
        _, _, _, _, infos = env.step({"agent_0": command, "agent_1": np.zeros(2)})
        changes.append(float(infos["agent_0"]["constraint"][0] - before))
    env.close()
    changes, predictions = np.array(changes), np.array(predictions)
    r2 = 1 - ((changes - predictions) ** 2).sum() / ((changes - changes.mean()) ** 2).sum()
    print(f"R² of the one-step constraint change predicted by the jacobian: {r2:.3f}")
    assert np.isfinite(r2)


def test_default_lag_is_pyflyts_stopping_distance_over_its_speed() -> None:
    # the braking path of a drone commanded to hover ends lag · v ahead (b(∞) = τ)
    env = two_drones(max_duration_seconds=10.0)
    env.reset(seed=0, options={"start": [[0.0, 0.0], [0.0, 4.0]], "goal": APART["goal"]})
    hover = {"agent_1": np.zeros(2)}
    for _ in range(20):  # two seconds at the full command: at speed
        env.step({"agent_0": np.array([1.0, 0.0]), **hover})
    speed, start = env.velocity[0, 0], env.position[0, 0]
    for _ in range(30):  # three seconds commanded to hover: stopped
        env.step({"agent_0": np.zeros(2), **hover})
    assert abs(env.velocity[0, 0]) < 0.1 * speed
    assert (env.position[0, 0] - start) / speed == pytest.approx(env.lag, rel=0.15)
    env.close()


def test_passes_pettingzoo_parallel_api_test() -> None:
    parallel_api_test(two_drones(), num_cycles=40)


def test_wrapper_and_safety_transform_pass_check_env_specs() -> None:
    env = safe(quadx_swarm_env(n_agents=3, max_duration_seconds=1.0, seed=0))
    check_env_specs(env)
    rollout = env.rollout(5)
    assert rollout["next", "agents", "safety", "lambda"].shape == (5, 3, 2)
    assert rollout["next", "cost"].shape == (5, 1)
    assert rollout["agents", "constraint_partner"].dtype == torch.int64


def lost_in_head_on_swap(env) -> int:
    env.set_seed(0)
    rollout = env.rollout(60, FlyToTarget(), break_when_any_done=True, auto_reset=True)
    return int((rollout["next", "agents", "cost"].sum(0) > 0).sum())


def head_on_env():
    """Two drones, reset to the exact head-on swap."""
    env = quadx_swarm_env(n_agents=2, max_duration_seconds=6.0)
    base = env.base_env._env
    reset = base.reset
    base.reset = lambda seed=None, options=None: reset(seed=seed, options=HEAD_ON)
    return env


def test_head_on_swap_collides_alone() -> None:
    assert lost_in_head_on_swap(head_on_env()) == 2


@pytest.mark.parametrize("solver", ["qp", "joint"])
def test_head_on_swap_does_not_collide_behind_the_layer(solver) -> None:
    # joint: the pair's correction shared, from the env's constraint_partner
    assert lost_in_head_on_swap(safe(head_on_env(), solver=solver)) == 0


def test_lost_drones_have_no_constraint_partner_and_the_joint_layer_projects() -> None:
    env = quadx_swarm_env(n_agents=3, n_constraints=2, max_duration_seconds=6.0)
    base = env.base_env._env
    reset = base.reset
    # drones 0 and 1 head-on, drone 2 hovering aside
    start = [*HEAD_ON["start"], [0.0, 3.0]]
    goal = [*HEAD_ON["goal"], [0.0, 3.0]]
    base.reset = lambda seed=None, options=None: reset(
        seed=seed, options={"start": start, "goal": goal}
    )
    for seed in range(5):  # the motor noise may let them pass: the first seed they meet
        env.set_seed(seed)
        td = env.reset()
        for _ in range(40):  # no layer
            td = env.step(FlyToTarget()(td))["next"]
            if not td["agents", "mask"].all():
                break
        if not td["agents", "mask"].all():
            break
    assert td["agents", "mask"].tolist() == [False, False, True]
    assert (td["agents", "constraint_partner"] == -1).all()  # lost, or against the lost
    layer = SafetyLayer(AnalyticConstraintModel(), solver="joint", margin=0.1)
    assert layer(FlyToTarget()(td))["agents", "action"].shape == (3, 2)
    env.close()


def test_collector_collects_from_the_safe_env() -> None:
    from torchrl.collectors import Collector

    env = safe(quadx_swarm_env(n_agents=2, max_duration_seconds=1.0, seed=0))
    collector = Collector(
        env,
        FlyToTarget(),
        frames_per_batch=10,
        total_frames=20,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["next", "agents", "constraint"].shape == (10, 2, 1)


@pytest.mark.slow
def test_parallel_env_steps_pybullet_worlds_in_worker_processes() -> None:
    from torchrl.envs import ParallelEnv

    env = ParallelEnv(2, lambda: quadx_swarm_env(n_agents=2, max_duration_seconds=1.0))
    safe_env = safe(env)
    rollout = safe_env.rollout(4, FlyToTarget())
    safe_env.close()
    assert rollout["next", "agents", "position"].shape == (2, 4, 2, 3)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n_agents": 1}, "n_agents must be an integer of at least 2, got 1"),
        ({"n_agents": 3, "n_constraints": 3}, r"n_constraints=3 must be an integer in \[1, "),
        ({"clearance": -0.1}, "clearance must be positive, got -0.1"),
        ({"targets": "circle"}, "unknown targets 'circle'; known: swap, random"),
        ({"agent_hz": 7}, "agent_hz must divide 120, got 7"),
        ({"lag": -1.0}, "lag must be non-negative, got -1.0"),
    ],
)
def test_bad_parameters_fail_in_one_line_naming_the_value(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        QuadXSwarmEnv(**kwargs)


def test_missing_pyflyt_fails_in_one_line_naming_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "PyFlyt.pz_envs.quadx_envs.ma_quadx_base_env", None)
    monkeypatch.delitem(sys.modules, "torchrl_safe_marl.envs.quadrotor.swarm")
    with warnings.catch_warnings(), pytest.raises(ImportError, match=r"\[pyflyt\]"):
        importlib.import_module("torchrl_safe_marl.envs.quadrotor.swarm")


def test_benchmark_flies_an_episode_and_merges_its_rows_by_setting() -> None:
    from benchmarks import quadrotor_safety

    env = quadrotor_safety.behind_layer(
        quadrotor_safety.swarm(2, "swap", 3.0), AnalyticConstraintModel()
    )
    env.set_seed(0)
    episode = quadrotor_safety.fly_episode(env, FlyToTarget(), 0.1)
    env.close()
    assert episode["lost"] == 0 and 0.0 <= episode["reached"] <= 1.0 and episode["steps"] <= 30
    old = [
        {"n_agents": 8, "targets": "swap", "method": "learned", "lost_total": 0},
        {"n_agents": 8, "targets": "swap", "method": "alone", "lost_total": 5},
    ]
    new = [
        {"n_agents": 8, "targets": "swap", "method": "alone", "lost_total": 9},
        {"n_agents": 4, "targets": "swap", "method": "alone", "lost_total": 1},
    ]
    rows = quadrotor_safety.merged(old, new)
    assert [(row["n_agents"], row["method"], row["lost_total"]) for row in rows] == [
        (4, "alone", 1),
        (8, "alone", 9),
        (8, "learned", 0),
    ]


def test_benchmark_run_keeps_the_rows_another_run_wrote_meanwhile(tmp_path, monkeypatch) -> None:
    import json

    from benchmarks import quadrotor_safety

    path = tmp_path / "quadrotor_safety.json"
    episode = {"lost": 0, "reached": 1.0, "time_to_target": 5.0}
    other = quadrotor_safety.summarise(16, "swap", "alone", [episode])
    layers = []

    def fly(args, out):  # another run finishes while this one flies
        path.write_text(json.dumps({"fly": [other]}))
        layers.append(quadrotor_safety.layer_options(args))
        return [quadrotor_safety.summarise(4, "swap", "first-order", [episode])]

    monkeypatch.setattr(quadrotor_safety, "fly", fly)
    argv = ["quadrotor_safety", "--part", "fly", "--out", str(tmp_path), "--layer-margin", "0.25"]
    monkeypatch.setattr(sys, "argv", argv)
    quadrotor_safety.main()
    rows = json.loads(path.read_text())["fly"]
    assert [(row["n_agents"], row["method"]) for row in rows] == [(4, "first-order"), (16, "alone")]
    assert layers == [{**quadrotor_safety.LAYER, "margin": 0.25}]
