"""The measurements of benchmarks/safety_cost.py and the summaries of benchmarks/safety.py
and benchmarks/safety_baselines.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from app_config import TINY_RUN, compose_config

from benchmarks import safety, safety_baselines, safety_cost
from torchrl_safe_marl import evaluate
from torchrl_safe_marl.report import Run
from torchrl_safe_marl.train import train

TINY_ROUNDS = [
    "env.num_envs=4",
    "collector.frames_per_batch=100",
    "buffer.batch_size=32",
    "buffer.size=1000",
    "train.updates_per_batch=2",
    "safety.pretrain.episodes=8",
    "safety.pretrain.epochs=2",
]


pytestmark = pytest.mark.usefixtures("single_thread")


def _change(problems: safety_cost.Problems, action: torch.Tensor) -> torch.Tensor:
    return safety_cost._linear(problems.jacobian, problems.partner, action)


@pytest.mark.parametrize("coupled", [False, True])
@pytest.mark.parametrize("fraction", [0.1, 0.6])
def test_random_problems_have_the_stated_active_fraction_and_are_feasible(
    coupled: bool, fraction: float
) -> None:
    problems = safety_cost.random_problems(3000, fraction, coupled=coupled, seed=0)
    assert problems.action.shape == (1000, 3, 2) and problems.constraint.shape == (1000, 3, 4)
    assert problems.active.float().mean().item() == pytest.approx(fraction, abs=0.02)
    excess = problems.constraint + _change(problems, problems.action)
    assert torch.equal(excess > 0, problems.active)
    assert (problems.partner >= 0).any() if coupled else (problems.partner == -1).all()


def test_projection_rates_are_positive_and_the_qp_results_satisfy_the_constraints() -> None:
    rates = safety_cost.projection_rates(rows=60, seconds=0.01, repeats=1)
    assert len(rates) == len(safety_cost.REGIMES) * 4
    assert all(r.rows_per_s > 0 and r.rows == 60 for r in rates)
    hard = [r for r in rates if r.method == "QP, hard"]
    assert all(r.max_violation < 1e-4 for r in hard)

    per_agent, joint = safety_cost.problem_sets(60)["dense"]
    calls = safety_cost.projections(per_agent, joint)
    action, constraint, jacobian = per_agent.flat()
    for method in ("QP, hard", f"QP, soft (ρ={safety_cost.RHO:g})"):
        out = calls[method]().action
        assert out.abs().max() <= 1 + 1e-6
        assert (constraint + (jacobian * out.unsqueeze(-2)).sum(-1)).max() < 1e-3, method
    joint_out = calls[f"joint QP, N={safety_cost.N_AGENTS}, soft"]().action
    assert (joint.constraint + _change(joint, joint_out)).max() < 1e-2
    closed = calls["closed form (Dalal prop. 1)"]().action
    untouched = ~per_agent.active.flatten(0, 1).any(-1)
    assert torch.equal(closed[untouched], action[untouched])


def test_layer_share_times_the_layer_inside_the_rounds() -> None:
    shares = safety_cost.layer_share(TINY_ROUNDS, rounds=2)
    safe, plain = shares.values()
    assert len(safe.rounds) == len(plain.rounds) == 2
    assert all(r.update_s > 0 for r in safe.rounds + plain.rounds)  # the timed rounds train
    assert all(0 < r.layer_s < r.collect_s <= r.round_s for r in safe.rounds)
    assert all(r.layer_s == 0 for r in plain.rounds)
    assert 0 < safe.layer_share < 1


def _run(collisions: list[float], episodes: list[float], eval_collisions: float) -> Run:
    frames = np.arange(1, len(collisions) + 1) * 1000
    return Run(
        Path("run"),
        "default",
        0,
        {
            "train/collisions": (frames, np.asarray(collisions)),
            "train/episodes": (frames, np.asarray(episodes)),
            "eval/collisions": (frames[-1:], np.asarray([eval_collisions])),
            "eval/episode_reward": (frames[-1:], np.asarray([-30.0])),
            "train/frames_per_s": (frames, np.full(len(frames), 100.0)),
        },
    )


def test_training_collisions_accumulate_mean_times_episodes() -> None:
    run = _run([2.0, 1.0, 0.5], [50, 50, 100], 0.3)
    frames, total = safety.training_collisions(run)
    np.testing.assert_array_equal(frames, [0, 1000, 2000, 3000])
    np.testing.assert_allclose(total, [0, 100, 150, 200])
    assert safety.collisions_per_episode(run) == pytest.approx(200 / 200)


def test_checks_compare_safe_maddpg_with_maddpg() -> None:
    baseline = safety.Result("navigation", safety.MADDPG, [_run([2.0], [50], 1.0)])
    safe = safety.Result("navigation", safety.SAFE, [_run([0.2], [50], 0.05)])
    met = [ok for ok, _ in safety.checks(safe, baseline)]
    assert met == [True, True, True]  # 95 % and 90 % fewer collisions, the same reward
    worse = safety.Result("navigation", safety.SAFE, [_run([0.5], [50], 0.2)])
    assert [ok for ok, _ in safety.checks(worse, baseline)] == [False, False, True]
    assert "–" in safety.table([baseline]) and "1.00 ± 0.00" in safety.table([baseline])


def test_missing_seeds_are_those_without_a_run_that_saved_its_last_frame(tmp_path) -> None:
    from benchmarks.sweeps import missing_seeds

    for seed, frames in ((0, 1000), (1, 500), (2, 1000)):
        run = tmp_path / str(seed)
        (run / ".hydra").mkdir(parents=True)
        config = f"seed: {seed}\ncollector:\n  total_frames: 1000\n"
        (run / ".hydra" / "config.yaml").write_text(config)
        (run / "checkpoints").mkdir()
        (run / "checkpoints" / f"checkpoint_{frames:09d}.pt").write_bytes(b"")
        (run / "checkpoints" / "last.pt").write_bytes(b"")  # written at every checkpoint
    assert missing_seeds(tmp_path, "0,1,2,3") == "1,3"
    assert missing_seeds(tmp_path, "0,2") == ""  # fewer seeds than the sweep holds
    (tmp_path / "1" / "checkpoints" / "checkpoint_000001000.pt").write_bytes(b"")
    assert missing_seeds(tmp_path, "1,2") == ""


def test_layer_at_evaluation_puts_the_safe_runs_model_behind_the_maddpg_policy(tmp_path) -> None:
    from app_config import compose_config

    from torchrl_safe_marl.train import train

    pretrain = ["safety.pretrain.episodes=400", "safety.pretrain.epochs=3"]  # a usable model
    tiny = [
        *(override for override in TINY_ROUNDS if not override.startswith("safety.")),
        "collector.total_frames=400",
        "collector.init_random_frames=200",
        "eval.interval_frames=400",
        "eval.episodes=4",
        "checkpoint.interval_frames=400",
        "progress_bar=false",
    ]
    runs = {}
    for setting, overrides in ((safety.MADDPG, []), (safety.SAFE, ["safety=learned", *pretrain])):
        run_dir = tmp_path / setting
        run_dir.mkdir()
        train(compose_config([*tiny, *overrides], run_dir))
        runs[setting] = safety.Result("navigation", setting, [Run(run_dir, setting, 0)])
    row = safety.layer_at_evaluation(runs[safety.MADDPG], runs[safety.SAFE], episodes=200)
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[:2] == ["navigation", "1"]
    alone, behind = (float(cell.split("±")[0]) for cell in (cells[2], cells[4]))
    assert behind < alone  # the untrained policy collides; the layer removes some of it


def test_run_sweep_trains_each_seed_into_its_own_directory(tmp_path) -> None:
    from benchmarks.sweeps import missing_seeds, run_sweep

    tiny = [
        "env.num_envs=4",
        "collector.frames_per_batch=100",
        "collector.total_frames=200",
        "collector.init_random_frames=100",
        "buffer.batch_size=32",
        "train.updates_per_batch=1",
        "eval.interval_frames=200",
        "eval.episodes=2",
        "checkpoint.interval_frames=200",
        "logger=none",
    ]
    run_sweep("tiny", tmp_path, tiny, "1", jobs=1)
    assert (tmp_path / "seed_1" / "checkpoints" / "checkpoint_000000200.pt").is_file()
    assert missing_seeds(tmp_path, "0,1") == "0"


def test_a_shaped_run_is_scored_under_the_scenarios_own_reward(tmp_path: Path) -> None:
    run_dir = tmp_path / safety_baselines.sweep_name("navigation", "shaping ×20") / "seed_0"
    overrides = ["collector.total_frames=400", "env.collision_penalty=20", "logger=none"]
    train(compose_config([*TINY_RUN, *overrides], run_dir))
    run = Run(run_dir, "shaping ×20", 0)
    assert safety_baselines.env_of(run) == "navigation"
    scored = safety_baselines.common_reward(run.path, "navigation")
    options = [f"checkpoint={run_dir}", "episodes=100", "seed=12345", "plots=0"]
    plain = evaluate.main([*options, "env.collision_penalty=1"])["checkpoint"]
    shaped = evaluate.main(options)["checkpoint"]
    assert scored == plain["episode_reward"]
    assert plain["collisions"] > 0 and shaped["episode_reward"] < scored
