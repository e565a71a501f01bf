"""Seed sweeps of the training app for the benchmark scripts, and their results.

A setting is a list of Hydra overrides; :func:`run_sweep` trains it for every seed
as one multirun of ``python -m torchrl_safe_marl.train`` (joblib launcher) into its
own sweep directory, which :func:`torchrl_safe_marl.report.find_runs` reads back.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from torchrl_safe_marl.report import Run, find_runs

ROOT = Path(__file__).resolve().parents[1]


def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every sweep benchmark takes: ``--seeds``, ``--jobs``, ``--extra``,
    ``--no-train``."""
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel (joblib)")
    parser.add_argument("--extra", default="", help="extra Hydra overrides for every run")
    parser.add_argument(
        "--no-train",
        action="store_true",
        help="train nothing: table the runs found as they are, finished or not (safe to run "
        "while a sweep is still training into the same directory)",
    )


def evaluated_runs(sweep_dir: Path) -> list[Run]:
    """The runs of ``sweep_dir`` that logged an evaluation (a run still in its first
    round has none, and no figure to table)."""
    return [run for run in find_runs(sweep_dir) if "eval/episode_reward" in run.scalars]


def missing_seeds(sweep_dir: Path, seeds: str) -> str:
    """The seeds of ``seeds`` (``"0,1,2"``) with no finished run in ``sweep_dir``, same form.

    A run has finished once it saved its checkpoint at its last frame (``last.pt`` is
    not enough: it is written at every periodic checkpoint too). Runs of other seeds
    are ignored, so a sweep over fewer seeds than the directory holds is not retrained.
    """
    finished = set()
    for config_path in sweep_dir.glob("*/.hydra/config.yaml"):
        config = OmegaConf.load(config_path)
        saved = (config_path.parents[1] / "checkpoints").glob("checkpoint_*.pt")
        if any(int(path.stem.split("_")[1]) >= config.collector.total_frames for path in saved):
            finished.add(int(config.seed))
    return ",".join(seed for seed in seeds.split(",") if int(seed) not in finished)


def run_sweep(label: str, sweep_dir: Path, overrides: Sequence[str], seeds: str, jobs: int) -> None:
    """Train ``overrides`` for ``seeds`` (``"0,1,2"``) as one multirun into ``sweep_dir``.

    Each run gets the directory ``seed_<seed>``, so training the missing seeds of a
    sweep later leaves its finished runs where they are. The cores are shared out
    between the ``jobs`` runs (``torch_threads``) unless ``overrides`` set it.
    """
    threads = max(1, (os.cpu_count() or 1) // jobs)
    command = [
        sys.executable,
        "-m",
        "torchrl_safe_marl.train",
        "-m",
        f"seed={seeds}",
        f"torch_threads={threads}",
        *overrides,
        "progress_bar=false",
        "hydra/launcher=joblib",
        f"hydra.launcher.n_jobs={jobs}",
        f"hydra.sweep.dir={sweep_dir}",
        "hydra.sweep.subdir=seed_${seed}",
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
