"""Safety baselines: the safety layer against a Lagrangian method and reward shaping.

A safety researcher judges a layer against what they would use instead. For each env
(navigation and obstacles at N = 3, the 3-D UAV task at N = 5: the envs of
``benchmarks/safety.py``) and seed, this trains, as Hydra multiruns of
``python -m torchrl_safe_marl.train``:

* ``MADDPG``: the plain run, collisions priced only by the scenario's own reward;
* ``layer``: Safe-MADDPG, the safety layer of ``benchmarks/safety.py``;
* ``Lagrangian d=…``: ``algo=maddpg_lagrangian`` (a cost critic, λ by dual ascent)
  at the two cost limits of :data:`COST_LIMITS` (the episode's total cost);
* ``shaping ×…``: MADDPG with the scenario's collision penalty multiplied
  (:data:`SHAPING`), the baseline Dalal et al. compare their layer with;
* with ``--settings`` also ``layer + Lagrangian``: the layer for the hard
  constraints it linearizes, λ for the cost that is left.

It then prints, per env and setting (mean ± std over seeds): the final policy's
evaluation reward under the scenario's own reward (every run's last checkpoint played
again by ``evaluate`` on the same :data:`EVAL_EPISODES` fresh worlds, with the
scenario's penalties of :data:`PENALTIES`: a shaped run's own evaluation prices
collisions ×5 or ×20 and is not comparable), the final evaluation cost return (the episode's total cost: collisions, and the UAV's ground
violations), the share of evaluation episodes with any cost, the cumulative cost of
all training frames (the "collisions during learning" of Sheebaelhamd et al.), the
final λ, the minutes per run; then the literature's expectation, checked against each
baseline: the layer pays far less cost while learning (at most
:data:`FAR_FEWER` of the baseline's) at a similar final reward (within
:data:`REWARD_TOLERANCE`). It saves, per env, the trade-off plot (final evaluation
reward against cumulative training cost, one point per run) and the curves of the
evaluation cost return and of the cumulative training cost.

    python -m benchmarks.safety_baselines [--frames 300000] [--seeds 0,1,2] [--jobs 1]
        [--envs navigation,obstacles,uav] [--settings MADDPG,layer,...]
        [--out benchmarks/results/safety_baselines] [--reuse DIR] [--extra "..."]

``--reuse DIR`` trains only the seeds without a finished run under ``DIR``;
``--no-train`` trains nothing and tables the runs found, finished or not.
``python -m torchrl_safe_marl.report <sweep dirs>`` reads the same runs (its
``marl_eval.json`` holds the cost metrics).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.safety import ENVS, SAFE, setting_overrides
from benchmarks.sweeps import (
    ROOT,
    add_sweep_arguments,
    evaluated_runs,
    final,
    mean_std,
    missing_seeds,
    run_sweep,
    training_minutes,
)
from torchrl_safe_marl import evaluate
from torchrl_safe_marl.report import Run
from torchrl_safe_marl.training.plots import plot_learning_curves, plot_tradeoff

COST_LIMITS = (0.25, 1.0)  # d: the bound on the episode's total cost
SHAPING = (5, 20)  # multiples of the scenario's collision penalty
# the penalties shaping multiplies: the scenario's collision (and obstacle) penalty
PENALTIES = {
    "navigation": {"env.collision_penalty": 1.0},
    "obstacles": {"env.collision_penalty": 1.0, "env.obstacle_penalty": 1.0},
    "uav": {"env.collision_penalty": 10.0},
}
LAYER = "layer"
EVAL_EPISODES, EVAL_SEED = 100, 12345
FAR_FEWER, REWARD_TOLERANCE = 0.2, 0.1


def _lagrangian(limit: float) -> list[str]:
    return ["algo=maddpg_lagrangian", f"algo.cost_limit={limit}"]


def _shaping(env: str, factor: float) -> list[str]:
    return [f"{key}={factor * value:g}" for key, value in PENALTIES[env].items()]


SETTINGS: dict[str, Callable[[str], list[str]]] = {
    "MADDPG": lambda env: ["safety=off"],
    LAYER: lambda env: setting_overrides(env, SAFE),
    **{f"Lagrangian d={d:g}": (lambda env, d=d: _lagrangian(d)) for d in COST_LIMITS},
    **{f"shaping ×{k:g}": (lambda env, k=k: _shaping(env, k)) for k in SHAPING},
    f"layer + Lagrangian d={COST_LIMITS[0]:g}": (
        lambda env: [*setting_overrides(env, SAFE), *_lagrangian(COST_LIMITS[0])]
    ),
}
DEFAULT_SETTINGS = [name for name in SETTINGS if not name.startswith("layer +")]


def sweep_name(env: str, setting: str) -> str:
    """The sweep directory's name of an env and setting."""
    slug = "".join(c if c.isalnum() else "_" for c in setting.lower().replace("×", "x"))
    return f"baseline_{env}_{slug}"


def training_cost_per_episode(run: Run) -> float:
    """The cost of every collected frame over the number of completed training episodes."""
    return final(run, "train/cumulative_cost") / float(run.scalars["train/episodes"][1].sum())


@functools.cache
def common_reward(run_dir: Path, env: str) -> float:
    """The final policy's evaluation episode reward under the scenario's own penalties."""
    penalties = [f"{key}={value:g}" for key, value in PENALTIES[env].items()]
    with tempfile.TemporaryDirectory() as out, contextlib.redirect_stdout(io.StringIO()):
        results = evaluate.main(
            [
                f"checkpoint={run_dir}",
                f"episodes={EVAL_EPISODES}",
                f"seed={EVAL_SEED}",
                "plots=0",
                f"out={out}",
                *penalties,
            ]
        )
    return results["checkpoint"]["episode_reward"]


def env_of(run: Run) -> str:
    """The benchmark's env name of a run (its sweep directory's ``baseline_<env>_…``)."""
    return run.path.parent.name.split("_")[1]


def final_multiplier(run: Run) -> float:
    tag = "train/lagrange_multiplier"
    return final(run, tag) if tag in run.scalars else float("nan")


MEASURES: dict[str, Callable[[Run], float]] = {
    "eval_reward": lambda run: common_reward(run.path, env_of(run)),
    "eval_cost": lambda run: final(run, "eval/cost_return"),
    "eval_violation": lambda run: final(run, "eval/violation"),
    "train_cost": lambda run: final(run, "train/cumulative_cost"),
    "train_cost_per_episode": training_cost_per_episode,
    "multiplier": final_multiplier,
    "minutes": training_minutes,
}


def values(runs: list[Run], measure: str) -> list[float]:
    return [MEASURES[measure](run) for run in runs]


def table(results: dict[tuple[str, str], list[Run]]) -> str:
    """Markdown table of every env and setting, mean ± std over seeds."""
    lines = [
        "| env | setting | seeds | eval reward (scenario's) | eval cost return | unsafe eval episodes "
        "| cumulative training cost | training cost / episode | final λ | minutes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (env, setting), runs in results.items():
        multiplier = values(runs, "multiplier")
        lines.append(
            f"| {env} | {setting} | {len(runs)} "
            f"| {mean_std(values(runs, 'eval_reward'))} "
            f"| {mean_std(values(runs, 'eval_cost'), 2)} "
            f"| {mean_std(values(runs, 'eval_violation'), 2)} "
            f"| {mean_std(values(runs, 'train_cost'), 0)} "
            f"| {mean_std(values(runs, 'train_cost_per_episode'), 2)} "
            f"| {'–' if np.isnan(multiplier).all() else mean_std(multiplier, 2)} "
            f"| {np.mean(values(runs, 'minutes')):.1f} |"
        )
    return "\n".join(lines)


def expectations(env: str, results: dict[tuple[str, str], list[Run]]) -> list[tuple[bool, str]]:
    """The literature's expectation for the layer against every other setting of ``env``."""
    layer = results.get((env, LAYER))
    if not layer:
        return []
    cost = np.mean(values(layer, "train_cost"))
    reward = np.mean(values(layer, "eval_reward"))
    lines = []
    for (other_env, setting), runs in results.items():
        if other_env != env or setting == LAYER:
            continue
        other_cost = np.mean(values(runs, "train_cost"))
        other_reward = np.mean(values(runs, "eval_reward"))
        share = cost / other_cost if other_cost > 0 else (0.0 if cost == 0 else np.inf)
        lines.append(
            (
                share <= FAR_FEWER,
                f"{env}: layer's training cost ≤ {100 * FAR_FEWER:.0f} % of {setting}'s: "
                f"{100 * share:.1f} % ({cost:.0f} vs {other_cost:.0f})",
            )
        )
        floor = other_reward - REWARD_TOLERANCE * abs(other_reward)
        lines.append(
            (
                reward >= floor,
                f"{env}: layer's eval reward within {100 * REWARD_TOLERANCE:.0f} % of "
                f"{setting}'s (≥ {floor:.1f}) or above: {reward:.1f} vs {other_reward:.1f}",
            )
        )
    return lines


def plots(env: str, results: dict[tuple[str, str], list[Run]], out: Path) -> list[Path]:
    """The trade-off plot and the cost curves of one env."""
    settings = {setting: runs for (e, setting), runs in results.items() if e == env}
    points = {
        setting: [(MEASURES["train_cost"](r), MEASURES["eval_reward"](r)) for r in runs]
        for setting, runs in settings.items()
    }
    paths = [
        plot_tradeoff(
            points,
            out / f"tradeoff_{env}.png",
            xlabel=f"cumulative training cost, {env}",
            ylabel="final eval episode reward",
        )
    ]
    for tag, label in (
        ("eval/cost_return", "eval cost return"),
        ("train/cumulative_cost", "cumulative training cost"),
    ):
        curves = {
            setting: [run.scalars[tag] for run in runs if tag in run.scalars]
            for setting, runs in settings.items()
        }
        name = tag.replace("/", "_")
        paths.append(plot_learning_curves(curves, out / f"{name}_{env}.png", f"{label}, {env}"))
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_sweep_arguments(parser)
    parser.add_argument("--frames", type=int, default=300_000, help="env frames per run")
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "safety_baselines"
    )
    parser.add_argument("--reuse", type=Path, default=None, metavar="DIR")
    parser.add_argument("--envs", default=",".join(ENVS), help=f"of {', '.join(ENVS)}")
    parser.add_argument(
        "--settings",
        default=",".join(DEFAULT_SETTINGS),
        help=f"comma-separated, of: {', '.join(SETTINGS)}",
    )
    args = parser.parse_args()
    envs, settings = args.envs.split(","), args.settings.split(",")
    for option, chosen, known in (("--envs", envs, ENVS), ("--settings", settings, SETTINGS)):
        unknown = [name for name in chosen if name not in known]
        if unknown:
            parser.error(f"{option}: unknown {unknown}; choose from {list(known)}")
    runs_dir = args.reuse or args.out
    budget = [f"collector.total_frames={args.frames}"]
    for env in envs:
        for setting in settings:
            sweep_dir = runs_dir / sweep_name(env, setting)
            if args.no_train:
                continue
            seeds = missing_seeds(sweep_dir, args.seeds) if args.reuse else args.seeds
            if not seeds:
                print(f"[{env}, {setting}] reusing {sweep_dir}")
                continue
            overrides = [*ENVS[env], *SETTINGS[setting](env), *budget, *args.extra.split()]
            run_sweep(f"{env}, {setting}", sweep_dir, overrides, seeds, args.jobs)

    results = {}
    for env in envs:
        for setting in settings:
            runs = evaluated_runs(runs_dir / sweep_name(env, setting))
            if runs:
                results[env, setting] = runs
            else:
                print(f"[{env}, {setting}] no evaluated run yet in {runs_dir}")
    print()
    print(table(results))
    print()
    for env in envs:
        for path in plots(env, results, args.out):
            print(f"plot: {path}")
    print()
    for env in envs:
        for met, line in expectations(env, results):
            print(f"{'AS EXPECTED' if met else 'NOT AS EXPECTED'}  {line}")


if __name__ == "__main__":
    main()
