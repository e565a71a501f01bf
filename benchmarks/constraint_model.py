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

The UAV part (``--part uav``) measures the layer where the action acts nonlinearly
(the thrust pointed by pitch and yaw), on the scripted benchmark "every UAV flies
straight at its target" (:class:`~torchrl_safe_marl.envs.scripted.TargetSeekingUAVController`:
every UAV converges and none yields), ``--uav-worlds`` worlds, one episode each, seed
``--seed``, at each ``--uav-agents`` N: collisions per episode without the layer,
with the analytic model (:class:`~torchrl_safe_marl.safety.AnalyticConstraintModel`
with the scenario's actuator) and with learned models fitted by two recipes of
``safety.pretrain`` (:data:`RECIPES`: Dalal et al.'s observation-only model on random
actions, and the action- and partner-observation model on target-seeking flights mixed
with random actions; with ``--ablations`` also :data:`ABLATIONS`; all on
``--uav-transitions`` agent-steps), each with the layer's ``iterations`` 1 and 3
(:data:`UAV_LAYER`).
It prints the share of the plain run's collisions removed, the progress towards the
targets (mean initial minus final distance) relative to the plain run's, the fit's
seconds, and the R² of the change of the nearest UAV's constraint on the plain run's
own transitions, over all of them and over those the step can make unsafe
(:func:`~torchrl_safe_marl.safety.pretrain.evaluate_constraint_model`).

    python -m benchmarks.constraint_model [--part random|uav|all] [--envs navigation,obstacles]
        [--worlds 200] [--seed 1] [--uav-agents 5,10] [--uav-worlds 64]
        [--uav-transitions 500000] [--ablations] [--override key=value ...]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import TransformedEnv

from benchmarks.safety_cost import compose_config
from benchmarks.timing import markdown_table
from torchrl_safe_marl.envs import ParticleEnv, make_env
from torchrl_safe_marl.envs.groups import agents_of
from torchrl_safe_marl.envs.scripted import TargetSeekingUAVController
from torchrl_safe_marl.safety import (
    AnalyticConstraintModel,
    FitReport,
    SafetyLayer,
    SafetyTransform,
)
from torchrl_safe_marl.safety.pretrain import (
    collect_transitions,
    evaluate_constraint_model,
    fit_constraint_model,
)
from torchrl_safe_marl.training import builders

# The layer of the UAV benchmark; ``iterations`` is set per row.
UAV_LAYER = {"solver": "qp", "soft": True, "rho": 100.0, "margin": 0.05}
# Each learned model's recipe: ``safety.pretrain`` overrides over conf/safety/layer.yaml
# and any further keyword arguments of ``fit_constraint_model``; every fit collects
# ``--uav-transitions`` agent-steps (a few minutes a fit on one core).
SCRIPTED = [
    "safety.pretrain.behaviour=scripted",
    "safety.pretrain.random_fraction=0.3",
    "safety.pretrain.action_noise=0.3",
]
ACTION = ["safety.pretrain.action_input=true"]
PARTNER = ["safety.pretrain.partner_observation=true"]
RECIPES: dict[str, tuple[list[str], dict]] = {
    "learned, Dalal: g(o), random actions": ([], {}),
    "learned: g(o, o_partner, a), target seeking + random": ([*ACTION, *PARTNER, *SCRIPTED], {}),
}
# With --ablations: the new recipe less one of its parts, or with more weight near binding.
ABLATIONS: dict[str, tuple[list[str], dict]] = {
    "learned: g(o, a), random actions": (ACTION, {}),
    "learned: g(o, a), target seeking + random": ([*ACTION, *SCRIPTED], {}),
    "learned: g(o, o_partner), target seeking + random": ([*PARTNER, *SCRIPTED], {}),
    "learned: g(o, o_partner, a), random actions": ([*ACTION, *PARTNER], {}),
    "learned: g(o, o_partner, a), target seeking + random, own action only": (
        [*ACTION, *PARTNER, *SCRIPTED],
        {"coupled": False},
    ),
    "learned: g(o, o_partner, a), target seeking + random, near_weight 5": (
        [*ACTION, *PARTNER, *SCRIPTED, "safety.pretrain.near_weight=5"],
        {},
    ),
}


def collisions_per_episode(
    cfg: DictConfig, layer: SafetyLayer | None, worlds: int, seed: int
) -> float:
    """Collisions per episode (summed over agents and steps) under uniformly random actions."""
    env = make_env(OmegaConf.to_container(cfg.env, resolve=True), seed=seed, num_envs=worlds)
    group = agents_of(env).group
    if layer is not None:
        env = TransformedEnv(env, SafetyTransform(layer))
    torch.manual_seed(seed)
    env.set_seed(seed)
    with torch.no_grad():
        rollout = env.rollout(cfg.env.max_steps, break_when_any_done=False)
    return rollout["next", group, "info", "collisions"].sum().item() / worlds


@dataclass
class ScriptedFlight:
    """The scripted UAV benchmark's outcome.

    Attributes:
        collisions: collisions per episode, summed over the UAVs and the steps.
        progress: mean over the UAVs of the initial minus the final distance to the target.
    """

    collisions: float
    progress: float


def scripted_uav_flight(
    env_cfg: DictConfig,
    model: TensorDictModuleBase | None,
    *,
    iterations: int = 1,
    worlds: int = 64,
    seed: int = 1,
    layer_options: dict | None = None,
) -> ScriptedFlight:
    """Every UAV flies straight at its target, behind the safety layer with ``model``.

    Args:
        env_cfg: the ``env`` config of a ``uav`` scenario (its ``max_steps`` steps).
        model: the constraint model of the layer; ``None``: no layer.

    Keyword Args:
        iterations: the layer's re-linearizations (``SafetyLayer(iterations=…)``).
        worlds: worlds, one episode each.
        seed: seed of the env.
        layer_options: the layer's other options, :data:`UAV_LAYER` by default.

    Returns:
        collisions per episode and progress towards the targets.
    """
    env = make_env(OmegaConf.to_container(env_cfg, resolve=True), seed=seed, num_envs=worlds)
    group = agents_of(env).group
    policy = TargetSeekingUAVController(group=group)
    if model is not None:
        layer = SafetyLayer(
            model,
            group=group,
            iterations=iterations,
            action_spec=env.full_action_spec[group, "action"],
            **(UAV_LAYER if layer_options is None else layer_options),
        )
        policy = TensorDictSequential(policy, layer)
    torch.manual_seed(seed)
    env.set_seed(seed)
    with torch.no_grad():
        rollout = env.rollout(env_cfg.max_steps, policy, break_when_any_done=False)
    distance = rollout[group, "info", "distance"]  # [B, T, N], before each step
    final = rollout["next", group, "info", "distance"][:, -1]  # [B, N]
    return ScriptedFlight(
        collisions=rollout["next", group, "info", "collisions"].sum().item() / worlds,
        progress=(distance[:, 0] - final).mean().item(),
    )


def pretrain_options(cfg: DictConfig, env: ParticleEnv) -> dict:
    """The keyword arguments of ``fit_constraint_model`` that ``cfg.safety.pretrain`` sets.

    What ``training/builders.py::build_constraint_model`` passes with ``fit=True``.
    """
    pretrain = cfg.safety.pretrain
    group = agents_of(env).group
    behaviour = {}
    if pretrain.behaviour == "scripted":
        if cfg.env.scenario != "uav":
            raise ValueError(
                f"safety.pretrain.behaviour=scripted knows the uav controller only, not "
                f"{cfg.env.scenario!r}"
            )
        behaviour = {
            "policy": TargetSeekingUAVController(group=group),
            "random_fraction": pretrain.random_fraction,
            "action_noise": pretrain.action_noise,
        }
    elif pretrain.behaviour != "random":
        raise ValueError(f"safety.pretrain.behaviour={pretrain.behaviour!r}: random | scripted")
    return {
        "num_episodes": pretrain.episodes,
        "hidden": pretrain.hidden,
        "epochs": pretrain.epochs,
        "batch_size": pretrain.batch_size,
        "lr": pretrain.lr,
        "seed": cfg.seed,
        "group": group,
        "action_input": pretrain.action_input,
        "partner_observation": pretrain.partner_observation,
        "near_weight": pretrain.near_weight,
        "actuator": env.scenario.actuator(),
        **behaviour,
    }


def uav_rows(
    n_agents: int,
    worlds: int,
    seed: int,
    transitions: int,
    overrides: list[str],
    recipes: dict[str, tuple[list[str], dict]] = RECIPES,
) -> list[tuple]:
    """The UAV benchmark's table rows at ``n_agents`` UAVs (see the module docstring)."""
    base = ["safety=learned", "env=uav", f"env.n_agents={n_agents}"]
    cfg = compose_config([*base, *overrides])
    episodes = max(1, round(transitions / (cfg.env.max_steps * n_agents)))
    env = make_env(OmegaConf.to_container(cfg.env, resolve=True), seed=cfg.seed)  # the fits'
    group = agents_of(env).group
    actuator = env.scenario.actuator()
    # the benchmark's own transitions: the plain run, flattened (its partners' observations kept)
    flights = collect_transitions(
        make_env(OmegaConf.to_container(cfg.env, resolve=True), num_envs=worlds),
        worlds,
        group=group,
        steps_per_episode=cfg.env.max_steps,
        seed=seed,
        policy=TargetSeekingUAVController(group=group),
        partner_observation=True,
    )
    models: dict[str, tuple[TensorDictModuleBase | None, FitReport | None, float | None]] = {
        "none": (None, None, None),
        "analytic": (AnalyticConstraintModel(group=group, actuator=actuator), None, None),
    }
    for name, (recipe, options) in recipes.items():
        recipe_cfg = compose_config(
            [*base, f"safety.pretrain.episodes={episodes}", *recipe, *overrides]
        )
        start = time.perf_counter()
        model, report = fit_constraint_model(
            env, **{**pretrain_options(recipe_cfg, env), **options}
        )
        seconds = time.perf_counter() - start
        print(
            f"N = {n_agents}, {name}: fitted in {seconds:.0f} s\n{report.summary()}\n", flush=True
        )
        models[name] = (
            model,
            evaluate_constraint_model(model, flights, actuator=actuator),
            seconds,
        )
    # the analytic model's R²: the env's first order at the executed action (any report has it)
    first_order = next(report for _, report, _ in models.values() if report is not None)
    plain = scripted_uav_flight(cfg.env, None, worlds=worlds, seed=seed)
    rows = []
    for name, (model, report, seconds) in models.items():
        r2 = "–"
        if report is not None:
            r2 = f"{report.heldout_r2_change[0]:.2f} / {report.heldout_r2_change_near[0]:.2f}"
        elif model is not None:
            near = first_order.analytic_r2_change_near[0]
            r2 = f"{first_order.analytic_r2_change[0]:.2f} / {near:.2f}"
        for iterations in (1,) if model is None else (1, 3):
            flight = plain
            if model is not None:
                flight = scripted_uav_flight(
                    cfg.env, model, iterations=iterations, worlds=worlds, seed=seed
                )
            removed = 1.0 - flight.collisions / plain.collisions if plain.collisions else 0.0
            rows.append(
                (
                    n_agents,
                    name,
                    "–" if model is None else iterations,
                    flight.collisions,
                    "–" if model is None else f"{removed:.1%}",
                    flight.progress / plain.progress,
                    r2,
                    "–" if seconds is None else f"{seconds:.0f}",
                )
            )
    return rows


UAV_HEADER = (
    "N",
    "constraint model",
    "iterations",
    "collisions / episode",
    "collisions removed",
    "progress to target, vs none",
    "R² of Δc, nearest UAV (all / can be violated)",
    "fit (s)",
)


def random_action_table(args: argparse.Namespace) -> str:
    """The navigation/obstacles part: fits, and collisions under random actions."""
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
        group = agents_of(env).group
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
    return markdown_table(header, rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("random", "uav", "all"), default="all")
    parser.add_argument("--envs", default="navigation,obstacles", help="envs to fit")
    parser.add_argument("--worlds", type=int, default=200, help="random-action episodes")
    parser.add_argument("--seed", type=int, default=1, help="seed of the measured episodes")
    parser.add_argument("--uav-agents", default="5,10", help="UAV counts of the UAV part")
    parser.add_argument("--uav-worlds", type=int, default=64, help="scripted UAV episodes")
    parser.add_argument(
        "--uav-transitions", type=int, default=500_000, help="agent-steps each UAV fit collects"
    )
    parser.add_argument(
        "--ablations", action="store_true", help="also fit the UAV recipe's ablations"
    )
    parser.add_argument("--override", nargs="*", default=[], help="extra Hydra overrides")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.part in ("random", "all"):
        print(random_action_table(args))
    if args.part in ("uav", "all"):
        rows = []
        for n_agents in (int(n) for n in args.uav_agents.split(",")):
            rows += uav_rows(
                n_agents,
                args.uav_worlds,
                args.seed,
                args.uav_transitions,
                args.override,
                {**RECIPES, **ABLATIONS} if args.ablations else RECIPES,
            )
        print(markdown_table(UAV_HEADER, rows))


if __name__ == "__main__":
    main()
