"""collector=multi_sync: TorchRL's MultiSyncCollector over worker processes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import torch
from app_config import steps_of
from hydra import compose, initialize_config_dir

from torchrl_safe_marl.algorithms import MADDPG
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.checkpoint import load_checkpoint

CONF = Path(__file__).resolve().parents[1] / "conf"
WORKERS = ["collector=multi_sync", "collector.num_workers=2", "env.num_envs=4"]


def test_workers_have_their_own_seeds_and_receive_the_policy_weights() -> None:
    overrides = [
        *WORKERS,
        "collector.frames_per_batch=200",
        "collector.total_frames=400",
        "collector.init_random_frames=0",
        "exploration=none",
    ]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    env = builders.build_env(cfg, seed=cfg.seed)
    algorithm = MADDPG(cfg, env)
    actor = algorithm.actor
    collector = builders.build_collector(cfg, env, algorithm.collection_policy, frames_done=0)
    try:
        batches = []
        for batch in collector:
            batches.append(batch)
            with torch.no_grad():
                for param in actor.parameters():
                    param.zero_()
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    first, second = batches
    # each round: 100 frames from each worker, its 4 worlds side by side
    assert first.batch_size == torch.Size([8, 25])
    start = first["agents", "observation"][:, 0]
    assert not torch.allclose(start[:4], start[4:])  # the workers' worlds differ
    assert first["agents", "action"].abs().sum() > 0
    # the zeroed actor reached both workers: a = tanh(0) = 0 everywhere
    assert torch.equal(second["agents", "action"], torch.zeros_like(second["agents", "action"]))


def test_multi_sync_run_through_the_app_trains_and_shuts_down(tmp_path: Path) -> None:
    command = [
        sys.executable,
        "-m",
        "torchrl_safe_marl.train",
        *WORKERS,
        "collector.frames_per_batch=200",
        "collector.total_frames=600",
        "collector.init_random_frames=200",
        "buffer.batch_size=32",
        "buffer.size=1000",
        "train.updates_per_batch=2",
        "eval.interval_frames=400",
        "eval.episodes=4",
        "checkpoint.interval_frames=400",
        "progress_bar=false",
        f"hydra.run.dir={tmp_path}",
    ]
    done = subprocess.run(
        command, cwd=CONF.parent, capture_output=True, text=True, timeout=600, check=False
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "final deterministic evaluation" in done.stdout
    state = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    # rounds at 200 (random warm-up, 100 frames a worker), 400 and 600 frames
    assert steps_of(state["counters"]) == (600, 6)
