"""The quadrotor swarm in the training app: the batched env, training, resuming, evaluating."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("PyFlyt", reason="needs the pyflyt extra: pip install '.[pyflyt]'")

from app_config import TINY_RUN, compose_config  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_safe_marl import evaluate  # noqa: E402
from torchrl_safe_marl.envs import make_env  # noqa: E402
from torchrl_safe_marl.envs.quadrotor.batched import QuadXSwarmBatchEnv  # noqa: E402
from torchrl_safe_marl.training.checkpoint import load_checkpoint, newest_checkpoint  # noqa: E402
from torchrl_safe_marl.training.experiment import Experiment  # noqa: E402

HEAD_ON = {"start": [[-0.5, 0.0], [0.5, 0.0]], "goal": [[1.5, 0.0], [-1.5, 0.0]]}
PYFLYT_RUN = [
    "env=pyflyt_swarm",
    "env.n_agents=3",
    "env.max_steps=20",
    *TINY_RUN,
    "env.num_envs=2",
    "eval.episodes=2",
]


def test_batched_swarm_passes_check_env_specs_with_the_particle_envs_keys() -> None:
    env = QuadXSwarmBatchEnv(num_envs=2, max_steps=4, n_agents=3, seed=0)
    check_env_specs(env)
    rollout = env.rollout(9, break_when_any_done=False)
    nxt = rollout["next"]
    assert nxt["agents", "observation"].shape == (2, 9, 3, 12 + 6 * 2)
    assert nxt["agents", "constraint_jacobian"].shape == (2, 9, 3, 2, 2)
    assert set(nxt["agents", "info"].keys()) == {"collisions", "distance", "reached", "success"}
    assert nxt["done"][:, :, 0].tolist() == [[False, False, False, True] * 2 + [False]] * 2
    env.close()


def test_a_lost_drone_stays_as_an_absorbing_state_until_every_drone_is_lost() -> None:
    env = QuadXSwarmBatchEnv(num_envs=1, max_steps=30, n_agents=2, seed=0)
    td = env.reset()
    env.worlds[0].reset(options=HEAD_ON)  # hand-placed, nose to nose
    towards = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]])
    for _ in range(30):
        td = env.step(td.set(("agents", "action"), towards))["next"]
        if td["agents", "info", "collisions"].any():
            break
    assert td["agents", "info", "collisions"].flatten().tolist() == [1.0, 1.0]
    assert td["agents", "reward"].flatten().lt(-9.0).all()
    assert td["cost"].item() == 2.0
    assert td["agents", "constraint_partner"].eq(-1).all()  # no partner once lost
    assert td["terminated"].item() and td["agents", "done"].all()
    env.close()


def test_make_env_builds_the_swarm_and_rejects_the_particle_worlds_keys() -> None:
    env = make_env({"scenario": "pyflyt_swarm", "num_envs": 2, "max_steps": 5, "n_agents": 2})
    assert isinstance(env, QuadXSwarmBatchEnv) and env.batch_size == (2,)
    env.close()
    with pytest.raises(ValueError, match="group_map"):
        make_env({"scenario": "pyflyt_swarm", "group_map": "all_in_one"})
    with pytest.raises(ValueError, match="max_steps"):
        QuadXSwarmBatchEnv(max_duration_seconds=3.0)


def test_safe_maddpg_trains_resumes_and_evaluates_on_pyflyt(tmp_path) -> None:
    overrides = [
        *PYFLYT_RUN,
        "safety=joint",
        "collector.total_frames=400",
        "eval.interval_frames=400",
        "checkpoint.interval_frames=200",
    ]
    stats = Experiment(compose_config(overrides, tmp_path)).run()
    assert stats["episodes"] == 2 and np.isfinite(stats["episode_reward"])
    assert {"safety_rate", "reach_rate", "intervention_rate"} <= set(stats)
    state = load_checkpoint(newest_checkpoint(tmp_path / "checkpoints"))
    assert state["counters"]["frames"] == 400
    assert "envs" not in state["run"] or not state["run"]["envs"]  # PyBullet cannot be saved
    # a longer run resumed from it starts new episodes and goes on to its frames
    longer = [*overrides, "collector.total_frames=600", "resume=auto"]
    resumed = Experiment(compose_config(longer, tmp_path))
    assert resumed.resumed_from is not None
    resumed.run()
    assert load_checkpoint(newest_checkpoint(tmp_path / "checkpoints"))["counters"]["frames"] == 600
    results = evaluate.main([f"checkpoint={tmp_path}", "episodes=2", f"out={tmp_path / 'eval'}"])
    assert set(results) == {"checkpoint", "random"}
    assert (tmp_path / "eval" / "trajectory_0.png").is_file()


def test_the_learned_layer_fits_on_held_commands_through_the_app(tmp_path) -> None:
    overrides = [
        *PYFLYT_RUN,
        "safety=learned",
        "safety.pretrain.hold=3",
        "safety.pretrain.episodes=2",
        "safety.pretrain.epochs=2",
        "safety.pretrain.hidden=16",
        "collector.total_frames=200",
        "eval.interval_frames=200",
    ]
    experiment = Experiment(compose_config(overrides, tmp_path))
    assert experiment.fit is not None and len(experiment.fit.heldout_r2) == 2  # K = 2
    assert (tmp_path / "constraint_model.pt").is_file()
    assert np.isfinite(experiment.run()["episode_reward"])


def test_the_swap_experiment_composes_both_arms() -> None:
    for safety in ("off", "joint"):
        cfg = compose_config(["+experiment=pyflyt_swap", f"safety={safety}"])
        assert cfg.env.scenario == "pyflyt_swarm" and cfg.env.n_agents == 4
        assert cfg.safety.enabled == (safety == "joint")
    assert cfg.safety.solver == "joint"
