"""Train small, fly large: per-agent safety, reach and success against N, method by method.

GCBF+'s test protocol (``test.py``) in physical terms, on ``env=swarm``: agents of
radius 0.05, starts and goals at least 0.2 apart, each goal within ±2 of its start on
each axis (``max_travel=2``), speed at most 0.5, 256 steps of 0.03 s; safe = never
closer than 0.1 to another agent, reached = within 0.1 of the goal at the end;
densities 0.5, 2 and 8 agents per unit area. For every density, N and seed every
method flies the same worlds (the same initial states and goals):

* ``go-to-goal``: the PD controller of :mod:`torchrl_safe_marl.envs.scripted`;
* ``go-to-goal + layer``: the same behind the analytic safety layer (``conf/safety/layer.yaml``
  with ``--layer-rho`` and ``--layer-margin``; on ``swarm`` by default those of
  ``conf/experiment/swarm_scaling.yaml``, ``rho = 1e4`` and ``margin = 0.01``, on ``uav``
  ``conf/safety/layer.yaml``'s ``rho = 100`` with ``margin = 0.05``). The slack penalty must exceed the multipliers of
  the hard projection for the soft one to equal it (an exact penalty): a swarm
  constraint moves by ``|g| = σ·dt²·accel/(m·d)``, 0.0018 to 0.018 per unit of action,
  so a full correction needs ``λ ≈ |a − ã|/|g|`` up to about 1,600; at the default
  ``rho = 100`` the layer stopped correcting at ``rho·|g|`` (0.18 of the action for a
  pair in near contact) and paid slack instead, and dense crowds grazed;
* ``ORCA``: RVO2 through ``pyrvo`` (``pip install ".[orca]"``), its velocity tracked by a
  proportional force controller in our world (:class:`~torchrl_safe_marl.envs.orca.ORCAController`);
* for each ``--checkpoints`` group (a name and its runs, one per training seed): the
  trained policy alone and behind the layer (the run's own, or the analytic one).

The table gives the per-agent rates (mean over seeds and worlds), the mean time to
goal of the agents that reach it (first step within 0.1) and the wall time; one plot
per density shows success against N, one line per method.

    python -m benchmarks.swarm_scaling [--densities 0.5,2,8] [--agents 8,64,256,1024]
        [--seeds 3] [--checkpoints NAME=RUN[,RUN...] ...] [--out docs/figures]
        [--scenario uav --agents 5,64,512]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModuleBase, TensorDictSequential

from benchmarks.timing import markdown_table
from torchrl_safe_marl.config_dir import compose_option, config_dir
from torchrl_safe_marl.envs.scripted import scripted_controller
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.checkpoint import load_checkpoint
from torchrl_safe_marl.training.experiment import Experiment
from torchrl_safe_marl.training.metrics import evaluation_rollout, first_episodes

PROTOCOL = {"max_steps": 256}  # GCBF+: 256 steps (of dt = 0.03 on swarm)
SWARM_PROTOCOL = {"max_travel": 2.0, "agent_size": 0.05, "min_separation": 0.2, "goal_radius": 0.1}
NOMINAL = {"swarm": "go-to-goal", "uav": "target-seeking"}  # the scripted controllers
# The layer of every "+ layer" row, by scenario (``--layer-margin``/``--layer-rho`` override):
# the swarm's, conf/experiment/swarm_scaling.yaml's (rho above the hard multipliers of its
# small jacobians, module docstring); the UAV's, conf/safety/layer.yaml's rho with margin 0.05.
LAYER = {"swarm": {"margin": 0.01, "rho": 1e4}, "uav": {"margin": 0.05, "rho": 100.0}}
AGENT_STEPS_PER_BATCH = 256  # worlds × agents of one evaluation batch (one world from N = 256)


def worlds_for(n_agents: int) -> int:
    """Worlds flown per seed: ``256 // N``, at least one."""
    return max(1, AGENT_STEPS_PER_BATCH // n_agents)


def protocol_config(
    base: DictConfig, scenario: str, n_agents: int, density: float, worlds: int
) -> DictConfig:
    """``base`` with the test protocol's world of ``n_agents`` at ``density``."""
    env = {**PROTOCOL, "n_agents": n_agents, "density": density}
    if scenario == "swarm":
        env.update(SWARM_PROTOCOL)
    else:  # the UAV: its own sizes and speeds, goals within the same reach
        env["max_travel"] = SWARM_PROTOCOL["max_travel"]
    return OmegaConf.merge(
        base, {"env": {**env, "constraints": True}, "eval": {"episodes": worlds}}
    )


def default_config(scenario: str) -> DictConfig:
    """The app's config with ``env=<scenario>`` (what a run of the scenario would use)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose("config", overrides=[f"env={scenario}", "logger=none", "torch_threads=1"])
    return OmegaConf.merge(cfg, {"run_dir": "unused"})


def analytic_layer(cfg: DictConfig, env, margin: float, rho: float) -> TensorDictModuleBase:
    """The app's safety layer (``conf/safety/layer.yaml``, analytic model) for ``env``,
    its thresholds tightened by ``margin``, its slack penalised by ``rho``."""
    plain = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))  # any safety option
    plain.safety = compose_option("safety", "layer")
    plain.safety.margin = margin
    plain.safety.rho = rho
    return builders.build_safety(plain, env)


def time_to_goal(rollout, dt: float) -> float:
    """Mean over the agents that reach their goal of the first time they are within reach."""
    reached = rollout["next", "agents", "info", "reached"].squeeze(-1) > 0  # [B, T, N]
    ever = reached.any(1)
    first = reached.float().argmax(1)  # first step index, [B, N]
    return float(((first + 1) * dt)[ever].mean()) if ever.any() else float("nan")


def fly(env, policy, max_steps: int, seed: int, dt: float) -> dict[str, float]:
    """One episode in every world of ``env`` (seeded) under ``policy``: its measures."""
    env.set_seed(seed)
    start = time.perf_counter()
    rollout = evaluation_rollout(env, policy, max_steps)
    seconds = time.perf_counter() - start
    summary = first_episodes(rollout, "agents")
    n_agents = rollout["agents", "position"].shape[-2]
    return {
        "safety_rate": summary["safety_rate"].mean().item(),
        "reach_rate": summary["reach_rate"].mean().item(),
        "success_rate": summary["success_rate"].mean().item(),
        "collisions_per_agent": summary["collisions"].mean().item() / n_agents,
        "time_to_goal": time_to_goal(rollout, dt),
        "seconds": seconds,
    }


def checkpoint_policies(
    name: str, run: str, cfg_of: callable, seed: int, margin: float, rho: float
) -> tuple[object, dict[str, TensorDictModuleBase]]:
    """The eval env of a checkpoint's config in the protocol's world, and its actor alone
    and behind the analytic layer (its own safety layer but for the margin and rho)."""
    state = load_checkpoint(run)
    cfg = cfg_of(OmegaConf.create(state["config"]))
    experiment = Experiment(cfg, training=False, eval_seed=seed)
    experiment.load_policy(state)
    env, actor = experiment.eval_env, experiment.algorithm.actor
    layer = analytic_layer(cfg, env, margin, rho)
    return env, {name: actor, f"{name} + layer": TensorDictSequential(actor, layer)}


def scripted_policies(
    cfg: DictConfig, env, scenario: str, margin: float, rho: float
) -> dict[str, TensorDictModuleBase]:
    """The scripted controller alone and behind the layer, and ORCA on 2-D worlds."""
    controller = scripted_controller(scenario, cfg.env, "agents")
    policies = {
        NOMINAL[scenario]: controller,
        f"{NOMINAL[scenario]} + layer": TensorDictSequential(
            controller, analytic_layer(cfg, env, margin, rho)
        ),
    }
    if scenario == "swarm":
        from torchrl_safe_marl.envs.orca import ORCAController

        policies["ORCA"] = ORCAController.for_env(env)
    return policies


def run(args: argparse.Namespace) -> dict:
    densities = [float(d) for d in args.densities.split(",")]
    counts = [int(n) for n in args.agents.split(",")]
    checkpoints = dict(item.split("=", 1) for item in args.checkpoints)
    base = default_config(args.scenario)
    results: dict[str, dict[str, list[dict[str, float]]]] = {}
    for density in densities:
        for n_agents in counts:
            worlds = worlds_for(n_agents)

            def cfg_of(cfg: DictConfig, n=n_agents, d=density, w=worlds) -> DictConfig:
                return protocol_config(cfg, args.scenario, n, d, w)

            cell = results.setdefault(f"{density:g}/{n_agents}", {})
            for seed in range(args.seeds):
                cfg = cfg_of(base)
                experiment = Experiment(cfg, training=False, eval_seed=seed)
                env, dt = experiment.eval_env, float(cfg.env.get("dt", 0.1))
                policies = scripted_policies(
                    cfg, env, args.scenario, args.layer_margin, args.layer_rho
                )
                for method, policy in policies.items():
                    cell.setdefault(method, []).append(
                        fly(env, policy, cfg.env.max_steps, seed, dt)
                    )
                for name, runs in checkpoints.items():
                    run_dirs = runs.split(",")
                    run_dir = run_dirs[seed % len(run_dirs)]  # seed s flies training seed s
                    ckpt_env, trained = checkpoint_policies(
                        name, run_dir, cfg_of, seed, args.layer_margin, args.layer_rho
                    )
                    for method, policy in trained.items():
                        cell.setdefault(method, []).append(
                            fly(ckpt_env, policy, cfg.env.max_steps, seed, dt)
                        )
            done = ", ".join(f"{m}: {mean(v, 'success_rate'):.3f}" for m, v in cell.items())
            print(
                f"density {density:g}, N={n_agents} ({worlds} worlds x {args.seeds} seeds): {done}",
                flush=True,
            )
    return results


def mean(values: list[dict[str, float]], key: str) -> float:
    numbers = [v[key] for v in values if v[key] == v[key]]  # nan: no agent reached
    return sum(numbers) / len(numbers) if numbers else float("nan")


def report(results: dict, args: argparse.Namespace) -> None:
    header = [
        "density",
        "N",
        "method",
        "safety %",
        "reach %",
        "success %",
        "time to goal s",
        "s / episode batch",
    ]
    rows = []
    for cell, methods in results.items():
        density, n_agents = cell.split("/")
        for method, values in methods.items():
            rows.append([
                density, n_agents, method,
                100 * mean(values, "safety_rate"), 100 * mean(values, "reach_rate"),
                100 * mean(values, "success_rate"), mean(values, "time_to_goal"),
                mean(values, "seconds"),
            ])  # fmt: skip
    title = (
        f"{args.scenario}, GCBF+'s protocol, {args.seeds} seeds, layer margin "
        f"{args.layer_margin:g}, rho {args.layer_rho:g}"
    )
    table = markdown_table(header, rows)
    print(f"\n{title}\n\n{table}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.md").write_text(f"{title}\n\n{table}\n")
        (out / f"{args.scenario}_scaling.json").write_text(json.dumps(results, indent=1))
        plot(results, out, args.scenario)


def plot(results: dict, out: Path, scenario: str) -> None:
    """Success against N, one line per method, one figure per density."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    densities = sorted({cell.split("/")[0] for cell in results}, key=float)
    fig, axes = plt.subplots(1, len(densities), figsize=(4.5 * len(densities), 3.6), squeeze=False)
    for ax, density in zip(axes[0], densities):
        cells = sorted(
            (c for c in results if c.startswith(f"{density}/")), key=lambda c: int(c.split("/")[1])
        )
        methods = list(results[cells[0]])
        for method in methods:
            counts = [int(c.split("/")[1]) for c in cells if method in results[c]]
            success = [
                100 * mean(results[c][method], "success_rate")
                for c in cells
                if method in results[c]
            ]
            ax.plot(counts, success, marker="o", label=method)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("agents N")
        ax.set_ylabel("success % (safe and reached)")
        ax.set_title(f"{scenario}, density {density}")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    path = out / f"{scenario}_scaling.png"
    fig.savefig(path, dpi=120)
    print(f"plot: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="swarm", choices=["swarm", "uav"])
    parser.add_argument("--densities", default="0.5,2,8")
    parser.add_argument("--agents", default="8,64,256,1024")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument(
        "--checkpoints", nargs="*", default=[], help="NAME=RUN[,RUN...]: trained runs, one per seed"
    )
    parser.add_argument("--out", default=None, help="directory for the JSON, table.md and the plot")
    parser.add_argument(
        "--layer-margin",
        type=float,
        default=None,
        help="the layer's safety.margin in every row (swarm: 0.01, uav: 0.05)",
    )
    parser.add_argument(
        "--layer-rho",
        type=float,
        default=None,
        help="the layer's safety.rho in every row (swarm: 1e4, uav: 100)",
    )
    args = parser.parse_args()
    for option, value in LAYER[args.scenario].items():
        if getattr(args, f"layer_{option}") is None:
            setattr(args, f"layer_{option}", value)
    torch.set_num_threads(1)
    start = time.perf_counter()
    report(run(args), args)
    print(f"\ntotal {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
