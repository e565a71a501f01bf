"""Safety benchmark: MADDPG against Safe-MADDPG on navigation, obstacles and the UAV task.

Trains, for seeds 0, 1, 2 and each env (navigation and obstacles at N = 3, the 3-D
UAV task at N = 5), MADDPG (``safety=off``) and Safe-MADDPG
(Dalal et al.'s safety layer after the exploration noise, with the learned
constraint model g(o; w_k) fitted on random-action episodes first, or on the UAV
the analytic model linearized at the proposed action (:data:`SAFETY`), the exact QP
over all constraints and the action box, soft constraints with ρ = 100, and the
critic learning Q of the policy's proposed action ã, ``algo.critic_action=proposed``,
charged β‖a* − ã‖, ``algo.correction_penalty``, with the task's β of
:data:`CORRECTION_PENALTY`),
each setting as a Hydra multirun of ``python -m torchrl_safe_marl.train`` (joblib
launcher) with the default run's other settings and ``--frames`` env frames. Agents
start apart on navigation too (``env.spawn_apart=true``; mpe2 may start them
overlapping, a collision no action can prevent), so that every episode starts safe. It
then reads the TensorBoard logs back and prints, per env and setting (mean ± std
over seeds):

* collisions per episode during training, over the whole run (warm-up included):
  the collisions of every completed training episode over their number;
* collisions per episode and episode reward of the final deterministic evaluation
  (``eval.episodes`` worlds, one episode each, with the layer for Safe-MADDPG);
* the layer's intervention rate during training and the minutes of training.

Targets, per env, on the means over seeds: Safe-MADDPG's evaluation collisions at
least 90 % fewer than MADDPG's, its training collisions at least 80 % fewer, and its
evaluation reward at most 10 % below MADDPG's (a higher reward passes too). A plot of
the cumulative collisions during training (mean with a ±1 std band over seeds) is
saved per env as ``cumulative_collisions_<env>.png`` under ``--out``.

    python -m benchmarks.safety [--part scripted|training|all] [--frames 700000]
        [--seeds 0,1,2] [--jobs 1] [--out benchmarks/results/safety] [--reuse DIR]
        [--envs navigation,obstacles,uav] [--settings MADDPG,Safe-MADDPG] [--extra "..."]
        [--scripted-worlds 64]

``--part scripted`` (minutes) prints only the layer under scripted target-seeking UAV
flights, beside the plain run (``benchmarks/scripted_layer.py``), with its PASS/MISS
lines; ``--part training`` only the MADDPG against Safe-MADDPG study.

``--reuse DIR`` takes the sweeps from ``DIR`` (an earlier ``--out``): only the seeds
without a finished run there are trained (into their own ``seed_<seed>``
directories), the finished runs are read back as they are. ``--no-train`` trains
nothing and tables what ``--reuse DIR`` (or ``--out``) holds, finished or not.
"""

from __future__ import annotations

import argparse
import contextlib
import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.scripted_layer import analytic_layer, scripted_table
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
from torchrl_safe_marl.training.plots import plot_learning_curves

ENVS = {
    "navigation": ["env=navigation", "env.n_agents=3", "env.spawn_apart=true"],
    "obstacles": ["env=obstacles", "env.n_agents=3"],
    # seed 000's own task; the pair clearance gets a margin of its own beside the
    # layer's (the thrust's linearization errs more than a force's)
    "uav": ["env=uav", "env.n_agents=5", "env.constraint_margin=0.03"],
}
MADDPG, SAFE = "MADDPG", "Safe-MADDPG"
LAYER = ["safety.solver=qp", "safety.soft=true", "algo.critic_action=proposed"]
# The constraint model per task: the learned g(o; w_k) where the env's force is linear
# in the action; on the UAV the analytic model linearized at the proposed action.
SAFETY = {
    "navigation": ["safety=learned", "safety.model=learned"],
    "obstacles": ["safety=learned", "safety.model=learned"],
    "uav": ["safety=layer", "safety.model=analytic"],
}
SETTINGS = (MADDPG, SAFE)
# β of Safe-MADDPG per task. Among agents alone (navigation) every correction is a
# conflict the agents can avoid by coordinating, and a full charge teaches them to;
# beside static obstacles the layer must also move agents around the obstacles, and a
# full charge teaches them to keep away from the obstacles and the landmarks beside
# them, so the charge is lower. Chosen on seed 0 pilots (docs/results.md, "Safe-MADDPG";
# docs/safety.md, "What the critic learns"); the UAV keeps the algorithm's default.
CORRECTION_PENALTY = {"navigation": 1.0, "obstacles": 0.3, "uav": 0.3}


def setting_overrides(env: str, setting: str) -> list[str]:
    """The overrides of one setting on one env."""
    if setting == MADDPG:
        return ["safety=off"]
    return [*SAFETY[env], *LAYER, f"algo.correction_penalty={CORRECTION_PENALTY[env]}"]


EVAL_REDUCTION, TRAIN_REDUCTION, REWARD_TOLERANCE = 0.9, 0.8, 0.1


def sweep_name(env: str, setting: str) -> str:
    """The sweep directory's name of an env and setting."""
    return f"setting_{env}_{setting.lower().replace('-', '_')}"


def training_collisions(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative collisions of the completed training episodes against env frames.

    Each batch logs the mean collisions of the episodes that ended in it
    (``train/collisions``) and their number (``train/episodes``); their product
    summed over batches counts every collision. Starts at ``(0, 0)``.
    """
    frames, collisions = run.scalars["train/collisions"]
    episode_frames, episodes = run.scalars["train/episodes"]
    if not np.array_equal(frames, episode_frames):
        raise ValueError(f"{run.path}: train/collisions and train/episodes are logged apart")
    return np.concatenate([[0], frames]), np.concatenate([[0.0], np.cumsum(collisions * episodes)])


def collisions_per_episode(run: Run) -> float:
    """Collisions per completed training episode over the whole run."""
    _, total = training_collisions(run)
    return float(total[-1] / run.scalars["train/episodes"][1].sum())


def intervention_rate(run: Run) -> float:
    """The layer's mean intervention rate over the run's batches (NaN without a layer)."""
    tag = "train/intervention_rate"
    return float(run.scalars[tag][1].mean()) if tag in run.scalars else float("nan")


MEASURES: dict[str, Callable[[Run], float]] = {
    "train_collisions": collisions_per_episode,
    "eval_collisions": lambda run: final(run, "eval/collisions"),
    "eval_reward": lambda run: final(run, "eval/episode_reward"),
    "intervention_rate": intervention_rate,
    "minutes": training_minutes,
}


@dataclass
class Result:
    """The runs of one setting on one env."""

    env: str
    setting: str
    runs: list[Run]

    def values(self, measure: str) -> list[float]:
        """The value of a measure of :data:`MEASURES` for every seed."""
        return [MEASURES[measure](run) for run in self.runs]

    def mean(self, measure: str) -> float:
        return float(np.mean(self.values(measure)))


def reduction(safe: float, baseline: float) -> float:
    """``1 − safe / baseline``: the share of the baseline's collisions avoided."""
    if baseline == 0:
        return 1.0 if safe == 0 else -np.inf
    return 1.0 - safe / baseline


def checks(safe: Result, baseline: Result) -> list[tuple[bool, str]]:
    """The three targets of one env: (met, description)."""
    lines = []
    for measure, target, label in (
        ("eval_collisions", EVAL_REDUCTION, "evaluation collisions"),
        ("train_collisions", TRAIN_REDUCTION, "training collisions"),
    ):
        cut = reduction(safe.mean(measure), baseline.mean(measure))
        change = f"{100 * cut:.1f} % fewer" if cut >= 0 else f"{-100 * cut:.1f} % more"
        lines.append(
            (
                cut >= target,
                f"{safe.env}: {label} ≥ {100 * target:.0f} % fewer than MADDPG's: {change} "
                f"({safe.mean(measure):.2f} vs {baseline.mean(measure):.2f})",
            )
        )
    reward, base_reward = safe.mean("eval_reward"), baseline.mean("eval_reward")
    floor = base_reward - REWARD_TOLERANCE * abs(base_reward)
    lines.append(
        (
            reward >= floor,
            f"{safe.env}: evaluation reward within {100 * REWARD_TOLERANCE:.0f} % of MADDPG's "
            f"(≥ {floor:.1f}): {reward:.1f} vs {base_reward:.1f}",
        )
    )
    return lines


def table(results: list[Result]) -> str:
    """Markdown table of every env and setting, mean ± std over seeds."""
    lines = [
        "| env | setting | seeds | training collisions / episode | eval collisions / episode "
        "| eval episode reward | intervention rate (training) | training minutes per run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for result in results:
        rate = result.values("intervention_rate")
        rate_cell = "–" if np.isnan(rate).all() else mean_std(rate, 3)
        lines.append(
            f"| {result.env} | {result.setting} | {len(result.runs)} "
            f"| {mean_std(result.values('train_collisions'), 2)} "
            f"| {mean_std(result.values('eval_collisions'), 2)} "
            f"| {mean_std(result.values('eval_reward'))} "
            f"| {rate_cell} "
            f"| {np.mean(result.values('minutes')):.1f} |"
        )
    return "\n".join(lines)


def layer_at_evaluation(baseline: Result, safe: Result, episodes: int) -> str:
    """MADDPG's final policies evaluated alone and behind the layer, on the same worlds.

    For every seed the MADDPG run's last checkpoint is evaluated
    (``python -m torchrl_safe_marl.evaluate``, ``episodes`` worlds) without a layer and
    with the layer of the Safe-MADDPG run of the same seed (``layer=analytic``, or
    ``layer=<constraint_model.pt>``, the learned model it fitted): the layer added to a
    policy trained without it.
    """
    analytic = "safety.model=analytic" in SAFETY[safe.env]
    models = {
        run.seed: "analytic" if analytic else run.path / "constraint_model.pt" for run in safe.runs
    }
    rows = {"alone": [], "behind": []}
    for run in baseline.runs:
        if run.seed not in models:
            continue
        options = [f"checkpoint={run.path}", f"episodes={episodes}", "plots=0", f"out={run.path}"]
        with contextlib.redirect_stdout(io.StringIO()):
            rows["alone"].append(evaluate.main(options)["checkpoint"])
            rows["behind"].append(
                evaluate.main([*options, f"layer={models[run.seed]}"])["checkpoint"]
            )
    cells = {
        name: (
            mean_std([r["collisions"] for r in values], 2),
            mean_std([r["episode_reward"] for r in values]),
        )
        for name, values in rows.items()
    }
    alone = np.mean([r["collisions"] for r in rows["alone"]])
    behind = np.mean([r["collisions"] for r in rows["behind"]])
    return (
        f"| {baseline.env} | {len(rows['alone'])} | {cells['alone'][0]} | {cells['alone'][1]} "
        f"| {cells['behind'][0]} | {cells['behind'][1]} | {100 * reduction(behind, alone):.0f} % |"
    )


# The scripted target-seeking flights (benchmarks/scripted_layer.py): seed 000's task
# at N = 5 and 10, with obstacles, and the swarm of 50.
SCRIPTED_SETTINGS = {
    "N=5": {"n_agents": 5},
    "N=10": {"n_agents": 10},
    "N=5, 3 obstacles": {"n_agents": 5, "n_obstacles": 3, "n_constraint_obstacles": 2},
    "N=10, 3 obstacles": {"n_agents": 10, "n_obstacles": 3, "n_constraint_obstacles": 2},
    "N=50": {"n_agents": 50},
}
SCRIPTED_LAYERS = {
    "analytic, QP": analytic_layer("qp"),
    "analytic, QP, 3 linearizations": analytic_layer("qp", iterations=3),
    "analytic, joint QP": analytic_layer("joint"),
}


def scripted_part(worlds: int) -> None:
    """The layer under target-seeking flights, beside the plain run, and its checks."""
    print(
        f"UAVs flown straight at their targets ({worlds} worlds, one 25-step episode each, "
        "seed 1), plain and behind the layer (soft, ρ = 100, margin 0.05):\n"
    )
    text, checks = scripted_table(SCRIPTED_SETTINGS, SCRIPTED_LAYERS, worlds=worlds)
    print(text)
    print()
    for met, line in checks:
        print(f"{'PASS' if met else 'MISS'}  {line}")
    print()


def parse_args() -> argparse.Namespace:
    """The options, with ``--envs`` and ``--settings`` split into checked lists."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_sweep_arguments(parser)
    parser.add_argument(
        "--part",
        choices=("scripted", "training", "all"),
        default="all",
        help="scripted: the layer under target-seeking UAV flights (minutes); "
        "training: MADDPG against Safe-MADDPG (hours)",
    )
    parser.add_argument("--scripted-worlds", type=int, default=64)
    parser.add_argument(
        "--frames",
        type=int,
        default=700_000,
        help="env frames per run (700k: the runs of docs/results.md)",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "safety")
    parser.add_argument(
        "--reuse",
        type=Path,
        default=None,
        metavar="DIR",
        help="read the finished sweeps under DIR instead of training them again",
    )
    parser.add_argument(
        "--eval-episodes", type=int, default=200, help="worlds of the layer-at-evaluation table"
    )
    parser.add_argument(
        "--envs",
        default=",".join(ENVS),
        help=f"comma-separated envs to run, of {', '.join(ENVS)} (e.g. one per process)",
    )
    parser.add_argument(
        "--settings",
        default=",".join(SETTINGS),
        help=f"comma-separated settings to train, of {', '.join(SETTINGS)} (e.g. one per "
        "process into the same --out; the tables need both, read back with --reuse)",
    )
    args = parser.parse_args()
    args.envs, args.settings = args.envs.split(","), args.settings.split(",")
    if args.part == "scripted":
        return args
    unknown = [env for env in args.envs if env not in ENVS]
    if unknown:
        parser.error(f"--envs: unknown env(s) {unknown}; choose from {list(ENVS)}")
    unknown = [setting for setting in args.settings if setting not in SETTINGS]
    if unknown:
        parser.error(f"--settings: unknown setting(s) {unknown}; choose from {list(SETTINGS)}")
    return args


def train_sweeps(args: argparse.Namespace, runs_dir: Path) -> None:
    """One multirun per env and setting into ``runs_dir``, skipping the seeds already there."""
    budget = [f"collector.total_frames={args.frames}"]
    for env in args.envs:
        for setting in args.settings:
            label = f"{env}, {setting}"
            sweep_dir = runs_dir / sweep_name(env, setting)
            if args.no_train:
                continue
            seeds = missing_seeds(sweep_dir, args.seeds) if args.reuse else args.seeds
            if not seeds:
                print(f"[{label}] reusing {sweep_dir}")
                continue
            run_sweep(
                label,
                sweep_dir,
                [*ENVS[env], *setting_overrides(env, setting), *budget, *args.extra.split()],
                seeds,
                args.jobs,
            )


def plot_collisions(by_key: dict[tuple[str, str], Result], envs: list[str], out: Path) -> None:
    """Per env, both settings' cumulative training collisions in one plot under ``out``."""
    for env in envs:
        curves = {
            setting: [training_collisions(run) for run in by_key[env, setting].runs]
            for setting in SETTINGS
        }
        path = plot_learning_curves(
            curves,
            out / f"cumulative_collisions_{env}.png",
            ylabel=f"cumulative collisions during training, {env}",
        )
        print(f"cumulative collisions plot: {path}")


def layer_at_evaluation_table(
    by_key: dict[tuple[str, str], Result], envs: list[str], episodes: int
) -> None:
    """MADDPG's final policies alone and behind Safe-MADDPG's layer, one row per env."""
    print(
        f"MADDPG's final policies behind the layer at evaluation only ({episodes} "
        "worlds, the constraint model of the Safe-MADDPG run of the same seed):\n"
    )
    print(
        "| env | seeds | collisions / episode, alone | reward, alone "
        "| collisions, behind the layer | reward, behind the layer | collisions avoided |"
    )
    print("|---|---|---|---|---|---|---|")
    for env in envs:
        print(layer_at_evaluation(by_key[env, MADDPG], by_key[env, SAFE], episodes))


def training_part(args: argparse.Namespace) -> None:
    """Train (or reuse) the sweeps, then the tables, plots and verdicts over every setting."""
    runs_dir = args.reuse or args.out
    train_sweeps(args, runs_dir)
    if set(args.settings) != set(SETTINGS):
        print(f"trained {args.settings} into {runs_dir}; the tables need both settings (--reuse)")
        return
    results = [
        Result(env, setting, evaluated_runs(runs_dir / sweep_name(env, setting)))
        for env in args.envs
        for setting in SETTINGS
    ]
    empty = [f"{r.env}, {r.setting}" for r in results if not r.runs]
    if empty:
        print(f"no evaluated run yet in {runs_dir} for {empty}; the tables need every setting")
        return
    print()
    print(table(results))
    print()
    by_key = {(r.env, r.setting): r for r in results}
    plot_collisions(by_key, args.envs, args.out)
    print()
    layer_at_evaluation_table(by_key, args.envs, args.eval_episodes)
    print()
    for env in args.envs:
        for met, line in checks(by_key[env, SAFE], by_key[env, MADDPG]):
            print(f"{'PASS' if met else 'MISS'}  {line}")


def main() -> None:
    args = parse_args()
    if args.part in ("scripted", "all"):
        scripted_part(args.scripted_worlds)
    if args.part in ("training", "all"):
        training_part(args)


if __name__ == "__main__":
    main()
