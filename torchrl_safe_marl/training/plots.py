"""Figures: agent trajectories of evaluation episodes and learning curves."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_trajectories(
    positions: np.ndarray,
    entity_positions: np.ndarray,
    path: Path,
    agent_radius: float | None = None,
    entity_radii: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Agent paths of one episode, seen from above (x–y), as a PNG.

    Args:
        positions: agent positions over the episode ``[T, N, D]``.
        entity_positions: landmarks/obstacles ``[M, D]`` (static over the episode).
        path: where to write the PNG.
        agent_radius: agent radius drawn at the final positions.
        entity_radii: radii of the landmarks/obstacles ``[M]``.
        title: figure title (e.g. the episode reward).
    """
    fig, ax = plt.subplots(figsize=(5, 5))
    colors = plt.cm.tab10(np.arange(positions.shape[1]) % 10)
    for index, (x, y) in enumerate(entity_positions[:, :2]):
        radius = 0.05 if entity_radii is None else float(entity_radii[index])
        ax.add_patch(plt.Circle((x, y), radius, color="0.4", alpha=0.6))
    for agent in range(positions.shape[1]):
        xy = positions[:, agent, :2]
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colors[agent], lw=1.5, label=f"agent {agent}")
        ax.plot(*xy[0], "o", color=colors[agent], ms=5, mfc="white")
        if agent_radius is not None:
            ax.add_patch(plt.Circle(xy[-1], agent_radius, color=colors[agent], alpha=0.35))
        ax.plot(*xy[-1], "o", color=colors[agent], ms=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=7)
    ax.grid(alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_learning_curves(
    curves: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]],
    path: Path,
    ylabel: str = "eval episode reward",
    reference_lines: Mapping[str, float] | None = None,
) -> Path:
    """Mean over seeds with a ±1 std band, one line per setting, as a PNG.

    Args:
        curves: setting → list over seeds of ``(frames, values)``; the seeds of a
            setting are put on a common frame grid by linear interpolation.
        path: where to write the PNG.
        ylabel: y-axis label.
        reference_lines: horizontal lines (label → value), e.g. a scripted controller.
    """
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label, runs in curves.items():
        grid = np.unique(np.concatenate([frames for frames, _ in runs]))
        grid = grid[
            (grid >= max(f.min() for f, _ in runs)) & (grid <= min(f.max() for f, _ in runs))
        ]
        stacked = np.stack([np.interp(grid, frames, values) for frames, values in runs])
        mean, std = stacked.mean(0), stacked.std(0)
        ax.plot(grid, mean, label=f"{label} (n={len(runs)})")
        ax.fill_between(grid, mean - std, mean + std, alpha=0.2)
    for label, value in (reference_lines or {}).items():
        ax.axhline(value, ls="--", lw=1, color="0.3")
        ax.text(ax.get_xlim()[0], value, f" {label}", va="bottom", fontsize=8)
    return _save(fig, ax, path, "env frames", ylabel)


def plot_tradeoff(
    points: Mapping[str, Sequence[tuple[float, float]]],
    path: Path,
    xlabel: str = "cumulative training cost",
    ylabel: str = "eval episode reward",
) -> Path:
    """One point per run, one colour per setting (e.g. reward against the cost paid
    while learning), as a PNG.

    Args:
        points: setting → list over runs of ``(x, y)``.
        path: where to write the PNG.
        xlabel, ylabel: the axes' labels.
    """
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label, runs in points.items():
        xs, ys = zip(*runs) if runs else ((), ())
        ax.scatter(xs, ys, label=f"{label} (n={len(runs)})", alpha=0.8)
    return _save(fig, ax, path, xlabel, ylabel)


def _save(fig: plt.Figure, ax: plt.Axes, path: Path, xlabel: str, ylabel: str) -> Path:
    """Label, grid and legend ``ax``, and write ``fig`` as a PNG at ``path``."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
