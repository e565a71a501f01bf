"""Bookkeeping of a training run: progress bar, periodic evaluation and checkpoints, summary."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from tqdm import tqdm

from torchrl_safe_marl.training.loggers import log_scalars


class ProgressBar:
    """A tqdm bar over ``cfg.collector.total_frames`` (off with ``progress_bar=false``) that
    shows the reward of the last episodes that ended in training and the latest
    evaluation's.

    A round in which no episode ended keeps the last shown training reward (not ``nan``);
    until the first episode ends, none is shown.

    Args:
        cfg (DictConfig): the run's config.
        frames_done (int): frames already done (non-zero when resuming).
    """

    def __init__(self, cfg: DictConfig, frames_done: int) -> None:
        self.bar = tqdm(
            total=cfg.collector.total_frames,
            initial=frames_done,
            disable=not cfg.progress_bar,
            unit="frames",
            dynamic_ncols=True,
        )
        self.postfix: dict[str, float] = {}

    def advance(
        self, frames: int, episodes: dict[str, float], evaluation: dict[str, float]
    ) -> dict[str, float]:
        """Move by ``frames``; show the episodes' reward (if any ended) and the evaluation's.

        Returns the shown values.
        """
        self.bar.update(frames)
        reward = episodes.get("episode_reward")
        if reward is not None and math.isfinite(reward):
            self.postfix["train_reward"] = reward
        if evaluation:
            self.postfix["eval_reward"] = evaluation["episode_reward"]
        if self.postfix:
            self.bar.set_postfix({k: f"{v:.1f}" for k, v in self.postfix.items()})
        return dict(self.postfix)

    def close(self) -> None:
        self.bar.close()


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

    The frames at which the next of each is due are part of a checkpoint
    (:meth:`state_dict`), so that a run resumed from a checkpoint written between two
    (after an interruption) evaluates at the same frames as the run it continues.

    Args:
        cfg (DictConfig): the run's config.
        frames_done (int): frames already done (non-zero when resuming).
        evaluate (callable): returns the evaluation metrics of the current policy.
        checkpoint (callable): saves a checkpoint and returns its path.
        logger: where ``eval/*`` scalars go (see :func:`log_scalars`).
        state (dict, optional): a checkpoint's :meth:`state_dict`; used where its
            intervals are the config's, else the next of each is due an interval after
            ``frames_done``.
    """

    def __init__(
        self,
        cfg: DictConfig,
        frames_done: int,
        evaluate: Callable[[], dict[str, float]],
        checkpoint: Callable[[], Path],
        logger,
        state: dict[str, int] | None = None,
    ) -> None:
        self.cfg, self.evaluate, self.checkpoint, self.logger = cfg, evaluate, checkpoint, logger
        self.next_eval = frames_done + cfg.eval.interval_frames
        self.next_checkpoint = frames_done + cfg.checkpoint.interval_frames
        if state and state.get("intervals") == self._intervals():
            self.next_eval = max(state["next_eval"], frames_done + 1)
            self.next_checkpoint = max(state["next_checkpoint"], frames_done + 1)
        self.stats: dict[str, float] = {}
        self.last_checkpoint: tuple[int, Path] | None = None

    def _intervals(self) -> list[int]:
        return [self.cfg.eval.interval_frames, self.cfg.checkpoint.interval_frames]

    def state_dict(self) -> dict[str, Any]:
        """The frames at which the next evaluation and checkpoint are due, and the intervals."""
        return {
            "next_eval": self.next_eval,
            "next_checkpoint": self.next_checkpoint,
            "intervals": self._intervals(),
        }

    def _save(self, frames: int) -> Path:
        path = self.checkpoint()
        self.last_checkpoint = (frames, path)
        return path

    def after_round(self, frames: int) -> dict[str, float]:
        """Evaluate and checkpoint if due at ``frames``; the latest evaluation metrics."""
        if frames >= self.cfg.collector.total_frames:
            return self.stats
        if frames >= self.next_eval:
            self.next_eval += self.cfg.eval.interval_frames
            self.stats = self.evaluate()
            log_scalars(self.logger, "eval", self.stats, frames)
        if frames >= self.next_checkpoint:
            self.next_checkpoint += self.cfg.checkpoint.interval_frames  # before: it is saved
            self._save(frames)
        return self.stats

    def checkpoint_at(self, frames: int) -> Path:
        """The checkpoint of ``frames``: the one this round wrote, or a new one."""
        if self.last_checkpoint is not None and self.last_checkpoint[0] == frames:
            return self.last_checkpoint[1]
        return self._save(frames)

    def finish(self, frames: int) -> dict[str, float]:
        """The final evaluation and checkpoint, logged and printed; the final metrics."""
        while self.next_eval <= frames:  # a run resumed past its end is due an interval on
            self.next_eval += self.cfg.eval.interval_frames
        while self.next_checkpoint <= frames:
            self.next_checkpoint += self.cfg.checkpoint.interval_frames
        stats = self.evaluate()
        log_scalars(self.logger, "eval", stats, frames)
        print_summary(self.cfg, stats, self._save(frames))
        return stats
