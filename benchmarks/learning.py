"""Learning benchmark: the default MADDPG run on navigation N=3 over seeds.

Runs ``python -m torchrl_safe_marl.train`` as a Hydra multirun (joblib launcher)
for every setting below and seeds 0, 1, 2, then reads the TensorBoard logs back
and prints the final deterministic evaluation reward (mean ± std over seeds)
beside the random policy and the scripted reference controller measured on the
same evaluation worlds, and saves the learning curves (mean with a ±1 std band).

    python -m benchmarks.learning [--seeds 0,1,2] [--jobs 1] [--extra "collector.total_frames=…"]
        [--reuse | --no-train] [--read-at FRAMES]

``--read-at FRAMES`` reads each run's periodic evaluation at ``FRAMES`` instead of its
final one, so runs longer than the default are read at the default run's length too
(a run is the same as a shorter one up to there: the run's length changes nothing
before its end).

Target (default MADDPG): at least −28.7 (85 % of the way from the random policy,
about −75.5, to the scripted controller, about −20.4), mean over 3 seeds.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict

from benchmarks.sweeps import (
    ROOT,
    add_sweep_arguments,
    evaluated_runs,
    final,
    missing_seeds,
    run_sweep,
    training_minutes,
)
from torchrl_safe_marl.envs.scripted import NavigationController
from torchrl_safe_marl.report import Run, save_curves, summary_table
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.metrics import evaluate

SETTINGS = {
    "MADDPG (centralized critic)": [],
    "independent DDPG": ["algo=iddpg", "critic=independent"],
    "MADDPG, KNN critic K=1": ["critic=knn", "critic.k=1"],
}
TARGET = -28.7


def reward_at(run: Run, frames: int | None) -> float:
    """The run's evaluation reward logged at ``frames`` (its final one if ``None``)."""
    if frames is None:
        return final(run, "eval/episode_reward")
    steps, values = run.scalars["eval/episode_reward"]
    matches = np.flatnonzero(steps == frames)
    if not matches.size:
        raise SystemExit(f"{run.path}: no evaluation at {frames} frames (logged: {steps.tolist()})")
    return float(values[matches[0]])


def baselines(extra: list[str]) -> dict[str, float]:
    """Random and scripted policies on the evaluation worlds of the default run."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=extra)
    with open_dict(cfg):
        cfg.run_dir = "unused"
    env = builders.build_env(cfg, seed=cfg.seed + 10_000, num_envs=cfg.eval.episodes)
    spec = env.full_action_spec
    torch.manual_seed(0)
    return {
        "random policy": evaluate(
            env, lambda td: td.update(spec.rand()), "agents", cfg.env.max_steps
        )["episode_reward"],
        "scripted controller": evaluate(
            env, NavigationController(cfg.env.n_agents), "agents", cfg.env.max_steps
        )["episode_reward"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_sweep_arguments(parser)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "learning")
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="train only the seeds without a finished run in their setting's sweep directory",
    )
    parser.add_argument(
        "--read-at",
        type=int,
        default=None,
        help="read the evaluation logged at this many frames instead of the final one",
    )
    args = parser.parse_args()
    extra = args.extra.split()
    for index, (label, overrides) in enumerate(SETTINGS.items()):
        sweep_dir = args.out / f"setting_{index}"
        if args.no_train:
            continue
        seeds = missing_seeds(sweep_dir, args.seeds) if args.reuse else args.seeds
        if not seeds:
            print(f"[{label}] reusing {sweep_dir}")
            continue
        run_sweep(label, sweep_dir, [*overrides, *extra], seeds, args.jobs)

    rows, curves = [], {}
    for index, label in enumerate(SETTINGS):
        runs = evaluated_runs(args.out / f"setting_{index}")
        finals = [reward_at(run, args.read_at) for run in runs]
        minutes = [training_minutes(run) for run in runs]
        frames = args.read_at or min(
            (int(run.scalars["eval/episode_reward"][0][-1]) for run in runs), default=0
        )
        rows.append((label, len(runs), np.mean(finals), np.std(finals), np.mean(minutes), frames))
        for run in runs:
            run.setting = label
        curves[label] = runs
    print(summary_table([run for runs in curves.values() for run in runs]))
    print()
    print("| setting | seeds | frames | eval episode reward | minutes per run |")
    print("|---|---|---|---|---|")
    for label, n_runs, mean, std, minutes, frames in rows:
        print(f"| {label} | {n_runs} | {frames:,} | {mean:.1f} ± {std:.1f} | {minutes:.1f} |")
    for label, value in baselines(extra).items():
        print(f"| {label} | – | – | {value:.1f} | – |")
    path = save_curves(
        [run for runs in curves.values() for run in runs],
        "eval/episode_reward",
        args.out / "learning_curves.png",
    )
    print(f"\nlearning curves: {path}")
    maddpg = rows[0][2]
    print(f"{'PASS' if maddpg >= TARGET else 'MISS'}  default MADDPG ≥ {TARGET}: {maddpg:.1f}")


if __name__ == "__main__":
    main()
