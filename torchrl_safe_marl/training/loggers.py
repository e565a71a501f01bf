"""TorchRL loggers for a run, from ``cfg.logger``."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger


def build_logger(cfg: DictConfig, run_dir: Path) -> Logger | None:
    """TensorBoard (``<run_dir>/tensorboard``), CSV (``<run_dir>/csv``) or none."""
    if cfg.logger.backend == "tensorboard":
        return TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir))
    if cfg.logger.backend == "csv":
        return CSVLogger(exp_name="csv", log_dir=str(run_dir))
    return None


def log_scalars(logger: Logger | None, prefix: str, values: dict[str, float], step: int) -> None:
    """Log ``values`` as ``<prefix>/<name>`` at ``step`` (frames)."""
    if logger is None:
        return
    for name, value in values.items():
        logger.log_scalar(f"{prefix}/{name}", float(value), step=step)
