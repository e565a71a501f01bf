"""Hydra entry point: ``python -m torchrl_safe_marl.train [overrides]``.

Composes ``conf/config.yaml`` and runs one :class:`~torchrl_safe_marl.training.experiment.Experiment`
of ``cfg.algo`` (MADDPG, independent DDPG, REINFORCE), with periodic evaluation and
checkpoints. TensorBoard curves go to ``<run_dir>/tensorboard`` and checkpoints to
``<run_dir>/checkpoints``.

``resume=PATH`` continues from a checkpoint, ``resume=auto`` from the run directory's
newest one (or starts afresh; a run that has already finished says so and exits 0).
Ctrl-C (SIGINT) or SIGTERM ends the round, writes a checkpoint and exits with status
128 + the signal's number, printing the command that resumes the run.
"""

from __future__ import annotations

import os
import shlex
import signal
import sys

import hydra
from omegaconf import DictConfig

from torchrl_safe_marl.config_dir import CONFIG_PATH
from torchrl_safe_marl.data_files import CheckpointError
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.training.experiment import Experiment
from torchrl_safe_marl.training.interruption import Interrupted
from torchrl_safe_marl.training.run_files import finished_run

# overrides the resume command sets itself
RESUME_KEYS = ("resume", "hydra.run.dir", "run_dir")


def train(cfg: DictConfig) -> dict[str, float]:
    """Run one training job; returns the final evaluation metrics.

    With ``resume=auto``, a run that has already finished (:func:`finished_run`) says so
    and returns no metrics (``{}``), without building or evaluating anything.
    """
    finished = finished_run(cfg)
    if finished is not None:
        print(finished, flush=True)
        return {}
    return Experiment(cfg).run()


def resume_command(run_dir: str, overrides: list[str]) -> str:
    """The command line that continues a run in ``run_dir`` from its newest checkpoint.

    Examples:
        >>> resume_command("outputs/run 1", ["env=uav", "resume=old.pt", "seed=3"])
        "python -m torchrl_safe_marl.train env=uav seed=3 'hydra.run.dir=outputs/run 1' resume=auto"
    """
    kept = [o for o in overrides if o.partition("=")[0].lstrip("+~") not in RESUME_KEYS]
    words = [*kept, f"hydra.run.dir={run_dir}", "resume=auto"]
    return "python -m torchrl_safe_marl.train " + " ".join(shlex.quote(w) for w in words)


def _task_overrides() -> list[str]:
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")
def main(cfg: DictConfig) -> float:
    """Hydra app; returns the final evaluation reward (for sweepers), NaN for a run that
    ``resume=auto`` finds finished (it exits with status 0 and evaluates nothing).

    A config value that cannot be used (a size that does not fit in memory, a run
    directory that cannot be written) or a checkpoint that cannot be read or written ends
    the run with one line naming the key or file, and no stack trace
    (``HYDRA_FULL_ERROR=1`` shows it, as for Hydra's own errors). An interrupted run
    prints where its checkpoint is and how to resume.
    """
    try:
        return train(cfg).get("episode_reward", float("nan"))
    except Interrupted as stop:
        print(
            f"{stop}\nresume with: {resume_command(cfg.run_dir, _task_overrides())}",
            file=sys.stderr,
            flush=True,
        )
        raise SystemExit(128 + int(getattr(signal, stop.signal_name, 0))) from None
    except (ConfigError, CheckpointError, KeyboardInterrupt) as error:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        if isinstance(error, KeyboardInterrupt):
            raise SystemExit(f"stopped: {error or 'interrupted'}") from None
        kind = "config error" if isinstance(error, ConfigError) else "checkpoint error"
        raise SystemExit(f"{kind}: {error}") from None


if __name__ == "__main__":
    main()
