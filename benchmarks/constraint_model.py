"""The learned constraint model: its fit, and what it does in the safety layer.

For each env (navigation and obstacles, N = 3, by default) the learned ``g(o; w_k)``
is fitted as the app fits it with ``safety=learned`` (``build_constraint_model`` of
``torchrl_safe_marl/training/builders.py``, with the pretrain settings of
``conf/safety/`` and the run's seed), and its held-out fit is printed per constraint
(:meth:`~torchrl_safe_marl.safety.pretrain.FitReport.summary`): the R² of the change
``Δc_k = c′_k − c_k`` of the learned model and of the env's analytic jacobian in the
same linear model (Dalal et al. eq. 2), and how closely ``g`` matches that jacobian.
Then the collisions per episode under uniformly random actions in ``--worlds``
worlds (one episode each, seed ``--seed``): without the layer, with the app's layer
(``safety.solver``, ``soft``, ``rho``, ``margin``) and the analytic model, and with
the same layer and the learned model.

    python benchmarks/constraint_model.py [--envs navigation,obstacles] [--worlds 200]
        [--seed 1] [--override key=value ...]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import TransformedEnv

sys.path.insert(0, str(Path(__file__).parent))
from safety_cost import compose_config  # noqa: E402
from timing import markdown_table  # noqa: E402

from torchrl_safe_marl.envs import make_env  # noqa: E402
from torchrl_safe_marl.safety import AnalyticConstraintModel, SafetyLayer, SafetyTransform  # noqa: E402
from torchrl_safe_marl.training import builders  # noqa: E402


def collisions_per_episode(
    cfg: DictConfig, layer: SafetyLayer | None, worlds: int, seed: int
) -> float:
    """Collisions per episode (summed over agents and steps) under uniformly random actions."""
    env = make_env(OmegaConf.to_container(cfg.env, resolve=True), seed=seed, num_envs=worlds)
    group = builders.agents_of(env).group
    if layer is not None:
        env = TransformedEnv(env, SafetyTransform(layer))
    torch.manual_seed(seed)
    env.set_seed(seed)
    with torch.no_grad():
        rollout = env.rollout(cfg.env.max_steps, break_when_any_done=False)
    return rollout["next", group, "info", "collisions"].sum().item() / worlds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", default="navigation,obstacles", help="envs to fit")
    parser.add_argument("--worlds", type=int, default=200, help="random-action episodes")
    parser.add_argument("--seed", type=int, default=1, help="seed of the random-action episodes")
    parser.add_argument("--override", nargs="*", default=[], help="extra Hydra overrides")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for name in args.envs.split(","):
        cfg = compose_config(["safety=learned", f"env={name}", *args.override])
        env = builders.build_env(cfg, seed=cfg.seed)
        start = time.perf_counter()
        learned, report = builders.build_constraint_model(cfg, env, fit=True)
        seconds = time.perf_counter() - start
        pretrain = cfg.safety.pretrain
        print(
            f"{name}: {pretrain.episodes} random-action episodes, hidden {pretrain.hidden}, "
            f"{pretrain.epochs} epochs, pair model with the partner's action: "
            f"{report.coupled}; {report.num_train} training and {report.num_heldout} held-out "
            f"transitions; fitted in {seconds:.0f} s\n{report.summary()}\n",
            flush=True,
        )
        group = builders.agents_of(env).group
        analytic = builders.build_safety(cfg, env, AnalyticConstraintModel(group=group))
        layers = {
            "random actions": None,
            "+ layer, analytic": analytic,
            "+ layer, learned": builders.build_safety(cfg, env, learned),
        }
        counts = {
            setting: collisions_per_episode(cfg, layer, args.worlds, args.seed)
            for setting, layer in layers.items()
        }
        rows.append(
            (
                name,
                f"{min(report.heldout_r2_change):.2f}–{max(report.heldout_r2_change):.2f}",
                f"{min(report.analytic_r2_change):.2f}–{max(report.analytic_r2_change):.2f}",
                *counts.values(),
            )
        )
    header = (
        "env",
        "R² of Δc, learned",
        "R² of Δc, analytic",
        *(f"collisions/episode, {setting}" for setting in layers),
    )
    print(markdown_table(header, rows))


if __name__ == "__main__":
    main()
