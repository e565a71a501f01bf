"""Seed sweeps of the training app for the benchmark scripts, and their results.

A setting is a list of Hydra overrides; :func:`run_sweep` trains it for every seed
as one multirun of ``python -m torchrl_safe_marl.train`` (joblib launcher) into its
own sweep directory, which :func:`torchrl_safe_marl.report.find_runs` reads back.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from torchrl_safe_marl.report import Run

ROOT = Path(__file__).resolve().parents[1]


def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every sweep benchmark takes: ``--seeds``, ``--jobs``, ``--extra``."""
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel (joblib)")
    parser.add_argument("--extra", default="", help="extra Hydra overrides for every run")


def is_complete(sweep_dir: Path, n_seeds: int) -> bool:
    """Whether every seed's run of the sweep finished: saved its checkpoint at its last frame.

    (``last.pt`` is not enough: it is written at every periodic checkpoint too.)
    """
    finished = 0
    for config in sweep_dir.glob("*/.hydra/config.yaml"):
        total = OmegaConf.load(config).collector.total_frames
        saved = (config.parents[1] / "checkpoints").glob("checkpoint_*.pt")
        finished += any(int(path.stem.split("_")[1]) >= total for path in saved)
    return finished == n_seeds


def run_sweep(label: str, sweep_dir: Path, overrides: Sequence[str], seeds: str, jobs: int) -> None:
    """Train ``overrides`` for ``seeds`` (``"0,1,2"``) as one multirun into ``sweep_dir``."""
    command = [
        sys.executable,
        "-m",
        "torchrl_safe_marl.train",
        "-m",
        f"seed={seeds}",
        *overrides,
        "progress_bar=false",
        "hydra/launcher=joblib",
        f"hydra.launcher.n_jobs={jobs}",
        f"hydra.sweep.dir={sweep_dir}",
    ]
    print(f"[{label}] {' '.join(command[2:])}", flush=True)
    subprocess.run(command, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def final(run: Run, tag: str) -> float:
    """The last logged value of ``tag``."""
    return float(run.scalars[tag][1][-1])


def training_minutes(run: Run) -> float:
    """Wall-clock minutes of the run's training loop (from its last ``frames_per_s``)."""
    frames, rate = run.scalars["train/frames_per_s"]
    return float(frames[-1] / rate[-1] / 60)


def mean_std(values: Sequence[float], digits: int = 1) -> str:
    """``mean ± std`` over seeds."""
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"
