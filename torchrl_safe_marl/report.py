"""Summarise a sweep: ``python -m torchrl_safe_marl.report <multirun dir> [<multirun dir> ...]``.

Reads the curves of every run under the directories, logged with ``logger=tensorboard``
(event files under ``tensorboard/``) or ``logger=csv`` (TorchRL's CSV files under
``csv/scalars/``); each run is a folder holding ``.hydra/overrides.yaml`` and either
(several directories read back as one study, e.g. a setting swept later beside the
first sweep's). A run resumed in its own directory logged some frames twice (those
after its last checkpoint); the value logged last counts. The report groups
the runs by their overrides without ``seed``, and prints a markdown table of the final
evaluation metrics (mean ± std over seeds per setting), with each team's reward and
the per-agent reach and success rates where the runs logged them. Learning curves
(mean with a ±1 std band over seeds) are saved as PNG next to the table
(``report.md``), and every run's evaluations, cost metrics included, go to
``marl_eval.json`` in the layout of marl-eval (``env → task → algorithm → run → step →
metric: [values]``), so that marl-eval or rliable can read the study.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torchrl_safe_marl.training.plots import plot_learning_curves

FINAL_METRICS = (
    "eval/episode_reward",
    "eval/distance",
    "eval/collisions",
    "eval/success",
    "eval/cost_return",
    "eval/violation",
    "eval/safety_rate",
    "train/cumulative_cost",
)
# marl-eval's metric names for ours; "return" is the one its tools look for
MARL_EVAL_METRICS = {
    "eval/episode_reward": "return",
    "eval/cost_return": "cost_return",
    "eval/violation": "violation",
    "eval/collisions": "collisions",
    "eval/success": "success",
    "eval/safety_rate": "safety_rate",
    "eval/reach_rate": "reach_rate",
    "eval/success_rate": "success_rate",
}
MARL_EVAL_ENV = "particle_world"
TEAM_REWARD = "_episode_reward"  # eval/<team>_episode_reward, where the group holds several teams
GOAL_RATES = ("eval/reach_rate", "eval/success_rate")  # logged where the agents have goals
IGNORED_OVERRIDES = ("seed", "hydra.", "run_dir", "progress_bar")


@dataclass
class Run:
    """One training run of a sweep."""

    path: Path
    setting: str
    seed: int | None
    scalars: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    @property
    def task(self) -> str:
        """The run's scenario (``env.scenario`` of its ``.hydra/config.yaml``)."""
        config = self.path / ".hydra" / "config.yaml"
        env = (yaml.safe_load(config.read_text()) or {}).get("env", {}) if config.is_file() else {}
        return str(env.get("scenario", "unknown"))


CSV_SCALARS = ("csv", "scalars")  # <run_dir>/csv/scalars/<tag>.csv: "step,value" lines


def _csv_points(path: Path) -> Iterator[tuple[int, float]]:
    """The ``step,value`` lines of one of TorchRL's CSV scalar files (a torn last line is
    skipped: the run may have been killed while writing it)."""
    for line in path.read_text().splitlines():
        step, _, value = line.partition(",")
        try:
            yield int(float(step)), float(value)
        except ValueError:
            continue


def read_scalars(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every scalar curve of a run as ``tag → (frames, values)``, from its TensorBoard
    event files and its CSV files alike; at a step logged more than once (a run resumed
    in its own directory), the last value logged."""
    curves: dict[str, dict[int, float]] = defaultdict(dict)
    for events in sorted(run_dir.rglob("events.out.tfevents.*")):  # by time of creation
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        for tag in accumulator.Tags()["scalars"]:
            for event in accumulator.Scalars(tag):
                curves[tag][event.step] = event.value
    csv_dir = run_dir.joinpath(*CSV_SCALARS)
    for path in sorted(csv_dir.rglob("*.csv")) if csv_dir.is_dir() else ():
        tag = path.relative_to(csv_dir).with_suffix("").as_posix()
        for step, value in _csv_points(path):
            curves[tag][step] = value
    return {
        tag: (np.asarray(sorted(points)), np.asarray([points[s] for s in sorted(points)]))
        for tag, points in curves.items()
    }


def has_logs(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds TensorBoard or CSV curves."""
    return (run_dir / "tensorboard").is_dir() or run_dir.joinpath(*CSV_SCALARS).is_dir()


def describe(overrides: list[str]) -> tuple[set[str], int | None]:
    """The overrides that define a run's setting (all but the seed) and its seed."""
    seed, kept = None, set()
    for override in overrides:
        key, _, value = override.partition("=")
        if key.lstrip("+") == "seed":
            seed = int(value)
        elif not key.lstrip("+").startswith(IGNORED_OVERRIDES):
            kept.add(override)
    return kept, seed


def find_runs(*sweep_dirs: Path) -> list[Run]:
    """Runs under the ``sweep_dirs`` that have TensorBoard or CSV logs, each run once.

    A run's setting is named by the overrides in which it differs from the other
    runs found (those shared by every run say nothing about the setting).
    """
    run_dirs = {
        overrides_file.parent.parent.resolve(): overrides_file
        for sweep_dir in sweep_dirs
        for overrides_file in sorted(sweep_dir.rglob(".hydra/overrides.yaml"))
    }
    found = [
        (run_dir, *describe(yaml.safe_load(overrides_file.read_text()) or []))
        for run_dir, overrides_file in run_dirs.items()
        if has_logs(run_dir)
    ]
    if not found:
        return []
    shared = set.intersection(*(overrides for _, overrides, _ in found))
    return [
        Run(run_dir, " ".join(sorted(overrides - shared)) or "default", seed, read_scalars(run_dir))
        for run_dir, overrides, seed in found
    ]


def summary_table(runs: list[Run], metrics: tuple[str, ...] = FINAL_METRICS) -> str:
    """Markdown table of the last logged value of each metric, mean ± std over seeds."""
    by_setting: dict[str, list[Run]] = defaultdict(list)
    for run in runs:
        by_setting[run.setting].append(run)
    header = ["setting", "seeds", *(f"final {m}" for m in metrics)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for setting, group in sorted(by_setting.items()):
        cells = [setting, str(len(group))]
        for metric in metrics:
            finals = [run.scalars[metric][1][-1] for run in group if metric in run.scalars]
            cells.append(f"{np.mean(finals):.2f} ± {np.std(finals):.2f}" if finals else "–")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def marl_eval_results(runs: list[Run]) -> dict:
    """The runs' evaluations in marl-eval's layout.

    ``particle_world → scenario → setting → run_<seed> → step_<k>`` holds the frames
    (``step_count``) and each evaluation metric as a one-element list (the logged mean
    over the evaluation episodes), with ``cumulative_cost``, the cost of every frame
    collected up to that evaluation; ``absolute_metrics`` holds the last evaluation's.
    """
    results: dict = defaultdict(lambda: defaultdict(dict))
    for index, run in enumerate(runs):
        if "eval/episode_reward" not in run.scalars:
            continue
        steps = run.scalars["eval/episode_reward"][0]
        entries: dict[str, dict] = {}
        for k, step in enumerate(steps):
            entry = {"step_count": int(step)}
            for tag, name in MARL_EVAL_METRICS.items():
                value = _value_at(run.scalars.get(tag), step)
                if value is not None:
                    entry[name] = [value]
            cost = _value_at(run.scalars.get("train/cumulative_cost"), step, at_or_before=True)
            if cost is not None:
                entry["cumulative_cost"] = [cost]
            entries[f"step_{k}"] = entry
        last = dict(entries[f"step_{len(steps) - 1}"])
        last.pop("step_count")
        entries["absolute_metrics"] = last
        name = f"run_{run.seed if run.seed is not None else index}"
        results[run.task][run.setting][name] = entries
    return {MARL_EVAL_ENV: results}


def _value_at(
    curve: tuple[np.ndarray, np.ndarray] | None, step: int, at_or_before: bool = False
) -> float | None:
    """The curve's value logged at ``step`` (or, with ``at_or_before``, the last one
    logged up to it); ``None`` where there is none."""
    if curve is None:
        return None
    steps, values = curve
    at = np.flatnonzero(steps <= step) if at_or_before else np.flatnonzero(steps == step)
    return float(values[at[-1]]) if at.size else None


def extra_metrics(runs: list[Run]) -> list[str]:
    """The reach and success rates, where any run logged them (scenarios whose agents
    have goals), then the per-group and per-team evaluation rewards that any run logged
    (chasing: pursuers, evaders), and the final distances (``eval/final_*``, e.g. the
    listener's and the centre-of-landmarks heuristic's)."""
    tags = {tag for run in runs for tag in run.scalars if tag.startswith("eval/")}
    rates = [tag for tag in GOAL_RATES if tag in tags]
    return rates + sorted(tag for tag in tags if tag.endswith(TEAM_REWARD) or "/final_" in tag)


def save_curves(runs: list[Run], metric: str, path: Path) -> Path | None:
    """Learning curves of ``metric`` per setting; ``None`` if no run logged it."""
    curves: dict[str, list] = defaultdict(list)
    for run in runs:
        if metric in run.scalars:
            curves[run.setting].append(run.scalars[metric])
    if not curves:
        return None
    return plot_learning_curves(curves, path, ylabel=metric)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(
        description="Summarise a Hydra multirun of torchrl_safe_marl.train"
    )
    parser.add_argument(
        "sweep_dirs",
        type=Path,
        nargs="+",
        metavar="sweep_dir",
        help="the multirun directory, or several that read back as one study",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="where to write report.md and plots (the first dir)"
    )
    args = parser.parse_args(argv)
    missing = [str(path) for path in args.sweep_dirs if not path.is_dir()]
    if missing:
        raise SystemExit(f"no such directory: {', '.join(missing)}")
    sweeps = ", ".join(str(path) for path in args.sweep_dirs)
    runs = find_runs(*args.sweep_dirs)
    if not runs:
        raise SystemExit(f"no runs with TensorBoard or CSV logs under {sweeps}")
    out = args.out or args.sweep_dirs[0]
    out.mkdir(parents=True, exist_ok=True)
    metrics = (*FINAL_METRICS, *extra_metrics(runs))
    table = summary_table(runs, metrics)
    lines = [f"# Sweep {sweeps}", "", table, ""]
    for metric in metrics:
        path = save_curves(runs, metric, out / f"{metric.replace('/', '_')}.png")
        if path is not None:
            lines.append(f"![{metric}]({path.name})")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    (out / "marl_eval.json").write_text(json.dumps(marl_eval_results(runs), indent=1) + "\n")
    print(table)
    print(f"\nreport: {out / 'report.md'}, marl-eval results: {out / 'marl_eval.json'}")
    return table


if __name__ == "__main__":
    main()
