"""Hydra entry point: ``python -m torchrl_safe_marl.train [overrides]``.

Composes ``conf/config.yaml`` and runs one :class:`~torchrl_safe_marl.training.experiment.Experiment`
of ``cfg.algo`` (MADDPG, independent DDPG, REINFORCE), with periodic evaluation and
checkpoints. TensorBoard curves go to ``<run_dir>/tensorboard`` and checkpoints to
``<run_dir>/checkpoints``.
"""

from __future__ import annotations

import os

import hydra
from omegaconf import DictConfig

from torchrl_safe_marl.config_dir import CONFIG_PATH
from torchrl_safe_marl.training.config import ConfigError
from torchrl_safe_marl.training.experiment import Experiment


def train(cfg: DictConfig) -> dict[str, float]:
    """Run one training job; returns the final evaluation metrics."""
    return Experiment(cfg).run()


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")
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
