"""Bookkeeping of a training run: progress bar, periodic evaluation and checkpoints, summary."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from omegaconf import DictConfig
from tqdm import tqdm

from torchrl_safe_marl.training.loggers import log_scalars


def progress_bar(cfg: DictConfig, frames_done: int) -> tqdm:
    """A tqdm bar over ``cfg.collector.total_frames`` (off with ``progress_bar=false``)."""
    return tqdm(
        total=cfg.collector.total_frames,
        initial=frames_done,
        disable=not cfg.progress_bar,
        unit="frames",
        dynamic_ncols=True,
    )


def advance(
    progress: tqdm, frames: int, episodes: dict[str, float], stats: dict[str, float]
) -> None:
    """Move the bar by ``frames`` and show the latest train and eval rewards."""
    progress.update(frames)
    postfix = {"train_reward": episodes.get("episode_reward", float("nan"))}
    if stats:
        postfix["eval_reward"] = stats["episode_reward"]
    progress.set_postfix({k: f"{v:.1f}" for k, v in postfix.items()})


def print_summary(cfg: DictConfig, stats: dict[str, float], checkpoint: Path) -> None:
    """The final evaluation and where the run's logs and checkpoint are."""
    run_dir = Path(cfg.run_dir)
    print(
        f"final deterministic evaluation over {cfg.eval.episodes} episodes: "
        + ", ".join(f"{k}={v:.2f}" for k, v in stats.items())
    )
    print(f"run directory:   {run_dir}")
    if cfg.logger.backend == "tensorboard":
        print(f"TensorBoard:     tensorboard --logdir {run_dir / 'tensorboard'}")
    print(f"checkpoint:      {checkpoint}")


class PeriodicEvaluation:
    """Deterministic evaluation every ``cfg.eval.interval_frames`` and checkpoints every
    ``cfg.checkpoint.interval_frames``, both logged; once more each at the end of the run
    (the round that reaches ``cfg.collector.total_frames`` leaves both to :meth:`finish`, so
    the last policy is evaluated and saved once).

    Args:
        cfg (DictConfig): the run's config.
        frames_done (int): frames already done (non-zero when resuming).
        evaluate (callable): returns the evaluation metrics of the current policy.
        checkpoint (callable): saves a checkpoint and returns its path.
        logger: where ``eval/*`` scalars go (see :func:`log_scalars`).
    """

    def __init__(
        self,
        cfg: DictConfig,
        frames_done: int,
        evaluate: Callable[[], dict[str, float]],
        checkpoint: Callable[[], Path],
        logger,
    ) -> None:
        self.cfg, self.evaluate, self.checkpoint, self.logger = cfg, evaluate, checkpoint, logger
        self.next_eval = frames_done + cfg.eval.interval_frames
        self.next_checkpoint = frames_done + cfg.checkpoint.interval_frames
        self.stats: dict[str, float] = {}

    def after_round(self, frames: int) -> dict[str, float]:
        """Evaluate and checkpoint if due at ``frames``; the latest evaluation metrics."""
        if frames >= self.cfg.collector.total_frames:
            return self.stats
        if frames >= self.next_eval:
            self.stats = self.evaluate()
            log_scalars(self.logger, "eval", self.stats, frames)
            self.next_eval += self.cfg.eval.interval_frames
        if frames >= self.next_checkpoint:
            self.checkpoint()
            self.next_checkpoint += self.cfg.checkpoint.interval_frames
        return self.stats

    def finish(self, frames: int) -> dict[str, float]:
        """The final evaluation and checkpoint, logged and printed; the final metrics."""
        stats = self.evaluate()
        log_scalars(self.logger, "eval", stats, frames)
        print_summary(self.cfg, stats, self.checkpoint())
        return stats
