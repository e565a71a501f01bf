"""Console output of a training run: the progress bar and the final summary."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig
from tqdm import tqdm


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
