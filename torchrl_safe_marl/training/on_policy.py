"""The on-policy training loop of ``algo=reinforce``.

Every round the collector gathers ``collector.frames_per_batch`` frames with the
stochastic policy, whole episodes of every world, and the REINFORCE loss takes one
gradient step on them (advantages from TorchRL's GAE estimator; the batch is then
discarded); the workers' policy weights are updated after each step. The logs,
evaluation and checkpoints are those of the off-policy loop.
"""

from __future__ import annotations

import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.checkpoint import load_checkpoint, save_checkpoint
from torchrl_safe_marl.training.loggers import build_logger, log_scalars
from torchrl_safe_marl.training.metrics import completed_episodes, evaluate, mean_of
from torchrl_safe_marl.training.progress import PeriodicEvaluation, advance, progress_bar
from torchrl_safe_marl.training.update import gradient_step


def train_on_policy(cfg: DictConfig) -> dict[str, float]:
    """Run one REINFORCE job (``cfg`` validated and seeded); the final eval metrics."""
    run_dir = Path(cfg.run_dir)
    env = builders.build_env(cfg, seed=cfg.seed)
    eval_env = builders.build_env(cfg, seed=cfg.seed + 10_000, num_envs=cfg.eval.episodes)
    agents = builders.agents_of(env)
    group, teams = agents.group, agents.teams
    actor = builders.build_stochastic_actor(cfg, env)
    loss = builders.build_reinforce_loss(cfg, env, actor, builders.build_state_value(cfg, env))
    optimizers = builders.build_reinforce_optimizers(cfg, loss)
    counters = {"frames": 0, "updates": 0}
    if cfg.resume:
        state = load_checkpoint(cfg.resume)
        loss.load_state_dict(state["loss"])
        for name, optimizer in optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
        counters.update(state["counters"])
    logger = build_logger(cfg, run_dir)
    collector = builders.build_collector(cfg, env, actor, counters["frames"])

    def checkpoint() -> Path:
        return save_checkpoint(
            run_dir / "checkpoints",
            counters["frames"],
            {
                "loss": loss.state_dict(),
                "policy": actor.state_dict(),
                "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
                "counters": dict(counters),
                "config": OmegaConf.to_yaml(cfg, resolve=True),
            },
        )

    max_steps = cfg.env.max_steps
    schedule = PeriodicEvaluation(
        cfg,
        counters["frames"],
        lambda: evaluate(eval_env, actor, group, max_steps, teams),
        checkpoint,
        logger,
    )
    progress = progress_bar(cfg, counters["frames"])
    frames_at_start = counters["frames"]
    start = time.perf_counter()
    for batch in collector:
        frames = batch.numel()
        counters["frames"] += frames
        # the advantages are computed with the baseline detached: each loss reaches its own network
        train_stats = gradient_step(loss, optimizers, None, batch, cfg.algo.max_grad_norm)
        counters["updates"] += 1
        collector.update_policy_weights_()
        episodes = mean_of(completed_episodes(batch, group, teams))
        log_scalars(logger, "train", {**episodes, **train_stats}, counters["frames"])
        log_scalars(
            logger,
            "train",
            {
                "sigma": batch.get((group, "scale")).mean().item(),
                "frames_per_s": (counters["frames"] - frames_at_start)
                / (time.perf_counter() - start),
                "updates": counters["updates"],
            },
            counters["frames"],
        )
        advance(progress, frames, episodes, schedule.after_round(counters["frames"]))
    progress.close()
    collector.shutdown()
    return schedule.finish(counters["frames"])
