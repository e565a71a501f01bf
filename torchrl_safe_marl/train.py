"""Hydra entry point: ``python -m torchrl_safe_marl.train [overrides]``.

Composes ``conf/config.yaml`` and runs the loop of ``cfg.algo``: off-policy (MADDPG,
independent DDPG: replay buffer, exploration noise, target networks; here) or
on-policy (REINFORCE: :mod:`torchrl_safe_marl.training.on_policy`), each with periodic
evaluation and checkpoints. TensorBoard curves go to ``<run_dir>/tensorboard`` and
checkpoints to ``<run_dir>/checkpoints``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.checkpoint import load_checkpoint, save_checkpoint
from torchrl_safe_marl.training.config import ON_POLICY_ALGOS, ConfigError, validate
from torchrl_safe_marl.training.loggers import build_logger, log_scalars
from torchrl_safe_marl.training.metrics import completed_episodes, evaluate, mean_of, safety_stats
from torchrl_safe_marl.training.on_policy import train_on_policy
from torchrl_safe_marl.training.progress import PeriodicEvaluation, advance, progress_bar
from torchrl_safe_marl.training.update import gradient_step


def train(cfg: DictConfig) -> dict[str, float]:
    """Run one training job; returns the final evaluation metrics."""
    validate(cfg)
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    if cfg.algo.name in ON_POLICY_ALGOS:
        return train_on_policy(cfg)
    return train_off_policy(cfg)


def train_off_policy(cfg: DictConfig) -> dict[str, float]:
    """MADDPG or independent DDPG: collection and replay rounds; the final eval metrics."""
    run_dir = Path(cfg.run_dir)
    env = builders.build_env(cfg, seed=cfg.seed)
    # sized before anything runs: a buffer.size the machine cannot hold fails here
    buffer = builders.build_replay_buffer(cfg, env)
    eval_env = builders.build_env(cfg, seed=cfg.seed + 10_000, num_envs=cfg.eval.episodes)
    agents = builders.agents_of(env)
    group, teams = agents.group, agents.teams
    actor = builders.build_actor(cfg, env)
    exploration = builders.build_exploration(cfg, env, actor)
    safety = None
    if cfg.safety.enabled:
        model, fit = builders.build_constraint_model(cfg, env, fit=not cfg.resume)
        if fit is not None:
            model.save(run_dir / "constraint_model.pt")
            print(
                "constraint model fit (held-out R² per constraint):",
                [round(r, 3) for r in fit.heldout_r2],
            )
        safety = builders.build_safety(cfg, env, model)
    policy = builders.build_policy(actor, exploration, safety)
    eval_policy = builders.build_eval_policy(actor, safety)
    loss, target_updater = builders.build_loss(cfg, env, actor, builders.build_critic(cfg, env))
    optimizers = builders.build_optimizers(cfg, loss)
    counters = {"frames": 0, "updates": 0}
    if cfg.resume:
        state = load_checkpoint(cfg.resume)
        loss.load_state_dict(state["loss"])
        policy.load_state_dict(state["policy"])
        for name, optimizer in optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
        counters.update(state["counters"])
    logger = build_logger(cfg, run_dir)
    if cfg.safety.enabled and fit is not None:
        for k, (mse, r2) in enumerate(zip(fit.heldout_mse, fit.heldout_r2)):
            log_scalars(logger, "safety_fit", {f"mse_{k}": mse, f"r2_{k}": r2}, 0)
    collector = builders.build_collector(cfg, env, policy, counters["frames"])
    checkpoint_dir = run_dir / "checkpoints"
    stored_keys = builders.replay_keys(env)
    safety_storage = (
        (cfg.safety.critic_action, cfg.safety.correction_penalty) if cfg.safety.enabled else ()
    )

    def checkpoint() -> Path:
        return save_checkpoint(
            checkpoint_dir,
            counters["frames"],
            {
                "loss": loss.state_dict(),
                "policy": policy.state_dict(),
                "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
                "counters": dict(counters),
                "config": OmegaConf.to_yaml(cfg, resolve=True),
            },
        )

    max_steps = cfg.env.max_steps
    schedule = PeriodicEvaluation(
        cfg,
        counters["frames"],
        lambda: evaluate(eval_env, eval_policy, group, max_steps, teams),
        checkpoint,
        logger,
    )
    progress = progress_bar(cfg, counters["frames"])
    start = time.perf_counter()
    for batch in collector:
        frames = batch.numel()
        counters["frames"] += frames
        buffer.extend(builders.replay_transitions(batch, stored_keys, group, *safety_storage))
        exploration.step(frames)
        train_stats = {}
        if (
            counters["frames"] >= cfg.collector.init_random_frames
            and len(buffer) >= cfg.buffer.batch_size
        ):
            for _ in range(cfg.train.updates_per_batch):
                train_stats = gradient_step(
                    loss, optimizers, target_updater, buffer.sample(), cfg.algo.max_grad_norm
                )
                counters["updates"] += 1
            if hasattr(exploration, "adapt"):
                exploration.adapt(buffer.sample())
            collector.update_policy_weights_()
        episodes = {
            **mean_of(completed_episodes(batch, group, teams)),
            **safety_stats(batch, group),
        }
        elapsed = time.perf_counter() - start
        log_scalars(logger, "train", {**episodes, **train_stats}, counters["frames"])
        log_scalars(
            logger,
            "train",
            {
                "sigma": float(exploration.sigma),
                "frames_per_s": counters["frames"] / elapsed,
                "updates": counters["updates"],
            },
            counters["frames"],
        )
        advance(progress, frames, episodes, schedule.after_round(counters["frames"]))
    progress.close()
    collector.shutdown()
    return schedule.finish(counters["frames"])


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    """Hydra app; returns the final evaluation reward (for sweepers).

    A config value that cannot be used ends the run with its message, which names the
    key, and no stack trace (``HYDRA_FULL_ERROR=1`` shows it, as for Hydra's own errors).
    """
    try:
        return train(cfg)["episode_reward"]
    except ConfigError as error:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        raise SystemExit(f"config error: {error}") from None


if __name__ == "__main__":
    main()
