"""MADDPG-Lagrangian: the multiplier's updates, the loss, a tiny run, and the CMDP metrics."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from app_config import TINY_RUN, compose_config
from tensordict import TensorDict

from torchrl_safe_marl import evaluate, report
from torchrl_safe_marl.algorithms import MADDPGLagrangian
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.modules import make_actor, make_critic
from torchrl_safe_marl.objectives import LagrangeMultiplier, MADDPGLagrangianLoss, MADDPGLoss
from torchrl_safe_marl.train import train
from torchrl_safe_marl.training.experiment import Experiment

N, OBS, ACT, BATCH = 3, 6, 2, 16


@pytest.mark.parametrize("rule", ["dual_ascent", "pid"])
def test_multiplier_rises_above_the_cost_limit_and_falls_to_zero_below_it(rule: str) -> None:
    multiplier = LagrangeMultiplier(cost_limit=2.0, rule=rule, lr=0.1, kp=0.1, ki=0.05)
    values = [multiplier.update(10.0) for _ in range(20)]
    assert values[-1] > 0.5
    assert all(later >= earlier for earlier, later in zip(values, values[1:]))
    falling = [multiplier.update(0.0) for _ in range(200)]
    assert falling[-1] == 0.0  # reaches 0 ...
    assert min(falling) >= 0.0  # ... and never goes below
    assert falling[0] < values[-1]


def test_multiplier_is_bounded_and_saved_in_the_state_dict() -> None:
    multiplier = LagrangeMultiplier(cost_limit=0.0, lr=10.0, max_value=3.0)
    assert multiplier.update(5.0) == 3.0
    restored = LagrangeMultiplier(cost_limit=0.0)
    restored.load_state_dict(multiplier.state_dict())
    assert float(restored.value) == 3.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"rule": "newton"}, "unknown Lagrange multiplier rule 'newton'"),
        ({"cost_limit": -1.0}, "cost_limit must be ≥ 0"),
        ({"initial_value": -0.5}, "initial Lagrange multiplier must be ≥ 0"),
    ],
)
def test_multiplier_rejects_bad_values_naming_them(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        LagrangeMultiplier(**{"cost_limit": 1.0, **kwargs})


def _batch() -> TensorDict:
    def step() -> TensorDict:
        return TensorDict(
            {"agents": TensorDict({"observation": torch.randn(BATCH, N, OBS)}, [BATCH, N])},
            [BATCH],
        )

    batch = step()
    batch["agents", "action"] = torch.rand(BATCH, N, ACT) * 2 - 1
    nxt = step()
    nxt["agents", "reward"] = torch.randn(BATCH, N, 1)
    nxt["agents", "cost"] = torch.randint(0, 2, (BATCH, N, 1)).float()
    nxt["agents", "done"] = torch.zeros(BATCH, N, 1, dtype=torch.bool)
    nxt["agents", "terminated"] = torch.zeros(BATCH, N, 1, dtype=torch.bool)
    batch["next"] = nxt
    return batch


def _losses(lagrange: float) -> tuple[MADDPGLagrangianLoss, MADDPGLoss]:
    torch.manual_seed(0)
    actor = make_actor(OBS, ACT, N)
    critic, cost_critic = (make_critic("centralized", OBS, ACT, N) for _ in range(2))
    multiplier = LagrangeMultiplier(cost_limit=0.0, initial_value=lagrange)
    loss = MADDPGLagrangianLoss(actor, critic, cost_critic, multiplier)
    loss.make_value_estimator(gamma=0.9)
    reward_only = MADDPGLoss(actor, critic)
    reward_only.make_value_estimator(gamma=0.9)
    return loss, reward_only


def test_lagrangian_loss_is_maddpgs_at_zero_multiplier() -> None:
    loss, reward_only = _losses(0.0)
    batch = _batch()
    out, expected = loss(batch.clone()), reward_only(batch.clone())
    torch.testing.assert_close(out["loss_actor"], expected["loss_actor"])
    torch.testing.assert_close(out["loss_value"], expected["loss_value"])
    assert out["loss_cost_value"] > 0


def test_lagrangian_actor_loss_weighs_the_cost_critic_by_the_multiplier() -> None:
    loss, _ = _losses(3.0)
    batch = _batch()
    reward_actor, _ = loss.reward_loss.loss_actor(batch.clone())  # -Q
    cost_actor, _ = loss.cost_loss.loss_actor(batch.clone())  # -Q_c
    out = loss(batch.clone())
    torch.testing.assert_close(out["loss_actor"], (reward_actor - 3.0 * cost_actor) / 4.0)


def test_each_lagrangian_term_reaches_only_its_own_networks() -> None:
    loss, _ = _losses(1.0)
    out = loss(_batch())
    groups = {
        "actor": loss.actor_network_params,
        "critic": loss.value_network_params,
        "cost_critic": loss.cost_value_network_params,
    }
    reaches = {
        "loss_actor": {"actor"},
        "loss_value": {"critic"},
        "loss_cost_value": {"cost_critic"},
    }
    for term, owners in reaches.items():
        loss.zero_grad(set_to_none=True)
        out[term].backward(retain_graph=True)
        for name, params in groups.items():
            touched = any(
                p.grad is not None and p.grad.abs().sum() > 0 for p in params.values(True, True)
            )
            assert touched == (name in owners), (term, name)


def _old_actor_loss(loss: MADDPGLagrangianLoss, batch: TensorDict) -> torch.Tensor:
    """The actor loss as computed before the actor ran once: one forward per critic."""
    index = loss.reward_loss._find_neighbours(batch)
    reward_actor, _ = loss.reward_loss._loss_actor(batch, index)
    cost_actor, _ = loss.cost_loss._loss_actor(batch, index)
    lagrange = float(loss.multiplier.value)
    return (reward_actor - lagrange * cost_actor) / (1.0 + lagrange)


def _actor_gradients(loss: MADDPGLagrangianLoss, value: torch.Tensor) -> list[torch.Tensor]:
    params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    return list(torch.autograd.grad(value, params))


@pytest.mark.parametrize(
    ("others_actions", "policy_reg_coef"), [("batch", 0.0), ("batch", 0.1), ("policy", 0.0)]
)
def test_lagrangian_actor_loss_and_gradients_equal_one_forward_per_critic(
    others_actions: str, policy_reg_coef: float
) -> None:
    torch.manual_seed(0)
    actor = make_actor(OBS, ACT, N, write_preactivation=True)
    critic, cost_critic = (make_critic("centralized", OBS, ACT, N) for _ in range(2))
    loss = MADDPGLagrangianLoss(
        actor,
        critic,
        cost_critic,
        LagrangeMultiplier(cost_limit=0.0, initial_value=2.0),
        others_actions=others_actions,
        policy_reg_coef=policy_reg_coef,
    )
    loss.make_value_estimator(gamma=0.9)
    batch = _batch()
    expected = _old_actor_loss(loss, batch.clone())
    actor_loss = loss(batch.clone())["loss_actor"]
    torch.testing.assert_close(actor_loss, expected)
    for got, want in zip(
        _actor_gradients(loss, actor_loss), _actor_gradients(loss, expected), strict=True
    ):
        torch.testing.assert_close(got, want)


def test_lagrangian_loss_runs_the_actor_once_per_call() -> None:
    loss, _ = _losses(1.0)
    actor = loss.reward_loss.actor_network
    calls = []
    handle = actor.register_forward_hook(lambda *args: calls.append(1))
    try:
        loss(_batch())
        assert len(calls) == 1  # the actor term's forward; the TD targets use the target actor
        calls.clear()
        _old_actor_loss(loss, _batch())
        assert len(calls) == 2  # what it was: once per critic
    finally:
        handle.remove()


def test_cost_critic_learns_the_cost_not_the_reward() -> None:
    loss, _ = _losses(0.0)
    batch = _batch()
    cost_target = loss.cost_loss.value_target(batch.clone())
    reward_target = loss.reward_loss.value_target(batch.clone())
    # y_c - γ Q_c' is the stored cost: the targets differ by the stored signals
    assert not torch.allclose(cost_target, reward_target)


TINY = [*TINY_RUN, "collector.total_frames=400", "eval.interval_frames=200"]


def test_tiny_lagrangian_run_trains_and_moves_the_multiplier(tmp_path: Path) -> None:
    cfg = compose_config(
        [
            *TINY,
            "algo=maddpg_lagrangian",
            "algo.cost_limit=0",
            "algo.lagrangian.lr=0.5",
            "env.n_agents=4",
            "logger=csv",
        ],
        tmp_path,
    )
    experiment = Experiment(cfg)
    assert isinstance(experiment.algorithm, MADDPGLagrangian)
    stats = experiment.run()
    assert torch.isfinite(torch.tensor(stats["episode_reward"]))
    assert "cost_return" in stats and "violation" in stats
    # four agents crowded in the unit square collide while learning: λ rose from 0
    assert experiment.counters["cost"] > 0
    assert float(experiment.algorithm.multiplier.value) > 0
    logged = (tmp_path / "csv" / "scalars" / "train" / "lagrange_multiplier.csv").read_text()
    assert logged.strip()


def test_lagrangian_with_the_safety_layer_composes(tmp_path: Path) -> None:
    stats = train(compose_config([*TINY, "algo=maddpg_lagrangian", "safety=layer"], tmp_path))
    assert torch.isfinite(torch.tensor(stats["cost_return"]))
    options = [f"checkpoint={tmp_path}", "episodes=4", "plots=0"]
    online = evaluate.main(options)["checkpoint"]["episode_reward"]
    assert evaluate.main([*options, "actor=target"])["checkpoint"]["episode_reward"] != online


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("algo.lagrangian.rule=newton", "algo.lagrangian.rule='newton'"),
        ("algo.cost_limit=-1", "algo.cost_limit"),
    ],
)
def test_bad_lagrangian_config_fails_naming_the_key(
    override: str, message: str, tmp_path: Path
) -> None:
    with pytest.raises(ConfigError, match=message):
        train(compose_config([*TINY, "algo=maddpg_lagrangian", override], tmp_path))


def test_training_logs_cost_metrics_and_report_writes_them_for_marl_eval(tmp_path: Path) -> None:
    for seed in (0, 1):
        run_dir = tmp_path / f"seed={seed}"
        train(compose_config([*TINY, f"seed={seed}", "env.n_agents=4", "logger=csv"], run_dir))
        (run_dir / ".hydra").mkdir(exist_ok=True)
        (run_dir / ".hydra" / "overrides.yaml").write_text(f"- seed={seed}\n")
        (run_dir / ".hydra" / "config.yaml").write_text("env:\n  scenario: navigation\n")
    table = report.main([str(tmp_path)])
    assert "final eval/cost_return" in table and "final train/cumulative_cost" in table
    results = json.loads((tmp_path / "marl_eval.json").read_text())
    runs = results["particle_world"]["navigation"]["default"]
    assert set(runs) == {"run_0", "run_1"}
    last = runs["run_0"]["absolute_metrics"]
    assert {"return", "cost_return", "violation", "cumulative_cost"} <= set(last)
    steps = [key for key in runs["run_0"] if key.startswith("step_")]
    counts = [runs["run_0"][key]["step_count"] for key in sorted(steps)]
    assert counts == sorted(counts) and counts[-1] == 400
    # the cumulative training cost never decreases
    costs = [runs["run_0"][f"step_{k}"]["cumulative_cost"][0] for k in range(len(steps))]
    assert costs == sorted(costs)
