"""The safety layer on real quadrotor physics: PyFlyt's QuadX drones on PyBullet.

Needs the ``pyflyt`` extra (``pip install ".[pyflyt]"``). Three parts:

* ``fit``: Dalal et al.'s step 1 on PyFlyt. ``fit_constraint_model`` is fitted on
  ``--fit-episodes`` episodes of the ``--fit-agents``-drone swap flown with random
  velocity commands (:data:`FIT_RECIPES`: uniformly random, Dalal's; the fly-to-target
  controller with half its commands random, whose drones meet; and that controller's
  commands each held for 3 agent steps, the model fitted on the change over them,
  ``c(s_{t+3}) ≈ c(s_t) + g(o_t)ᵀa_t``, then refitted in three more rounds on episodes
  flown behind the layer with the model of the round before, :func:`fit_one`), and its
  held-out R² of the constraint change ``Δc`` is printed beside that of the env's
  first-order jacobian, as ``benchmarks/constraint_model.py`` reports it for our own
  env (for a held recipe the change is over the hold, and the first-order column is
  the env's one-step jacobian against it). The model of :data:`LAYER_RECIPE` is saved
  to ``<out>/constraint_model_k<K>.pt`` (:func:`model_path`): a model reads the
  observation of ``K`` nearest drones, so the ``learned`` flights at N take the model
  of N's ``K`` (N = 4 one fitted with ``--fit-agents 4``, N = 8 and 16 the default's).
* ``fly``: the scripted fly-to-target velocity controller
  (:class:`~torchrl_safe_marl.envs.quadrotor.controller.FlyToTarget`) at each N of
  ``--agents``, on the antipodal swap and on random targets, ``--seeds`` seeds ×
  ``--episodes`` episodes of at most ``--duration`` seconds (seeds from
  ``--seed-offset``, 0: the evaluation's; tune on others): alone, behind the layer
  with the env's first-order model (:class:`~torchrl_safe_marl.safety.AnalyticConstraintModel`)
  and behind the layer with the learned model (:data:`LAYER`). Per method: drones lost
  to collisions (per episode, and the episodes that lost any), the share of drones that
  reached their target, and the mean time to target of those that did. An episode
  ends early once every drone has reached its target or is lost (PyFlyt's motor noise
  keeps a hovering drone wandering about its target, in and out of ``goal_radius``).
* ``timing``: one step of ``--timing-agents`` drones, median over interleaved repeats,
  of PyFlyt's own ``MAQuadXHoverEnv`` in velocity mode, of our PettingZoo env, and of
  our env through TorchRL's ``PettingZooWrapper`` with the ``SafetyTransform``.

Results go to ``<out>/quadrotor_safety.json`` (the fits by ``--fit-agents``, the
flights merged row by row over runs) and ``<out>/table_<part>.md``
(``benchmarks/results/quadrotor_safety`` by default).

    python -m benchmarks.quadrotor_safety [--part fit|fly|timing|all] [--agents 4,8,16]
        [--targets swap,random] [--seeds 3] [--episodes 10] [--duration 20]
        [--methods alone,first-order,learned] [--fit-agents 8] [--fit-episodes 12]
        [--model PATH] [--seed-offset 0] [--layer-rho 100] [--layer-margin 0.2]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import EnvBase, TransformedEnv

from benchmarks.timing import interleaved_rates, markdown_table
from torchrl_safe_marl.envs.quadrotor import QuadXSwarmEnv, quadx_swarm_env
from torchrl_safe_marl.envs.quadrotor.controller import FlyToTarget
from torchrl_safe_marl.safety import (
    AnalyticConstraintModel,
    FitReport,
    LearnedConstraintModel,
    SafetyLayer,
    SafetyTransform,
)
from torchrl_safe_marl.safety.pretrain import collect_transitions, fit_constraint_model

DEFAULT_OUT = Path("benchmarks/results/quadrotor_safety")
# the env of every part: K nearest drones, clearance, the constraints' look-ahead and lag
# (lag: the braking time PyFlyt's QuadX takes to stop from a velocity command, its
# stopping distance over its speed; horizon: long enough for that stop)
ENV = {"clearance": 0.3, "horizon": 2.0, "lag": 0.65, "radius": 2.0, "agent_hz": 10}
# joint: the two drones of a pair share its correction (per-agent "qp" projections each
# spend the pair's whole margin, and together overshoot it); margin: the buffer against
# the constraint model's error (0.2: the learned model's held-out error of the change is
# 0.15-0.19; 0.1 left it losing drones, docs/results.md)
LAYER = {"solver": "joint", "soft": True, "rho": 100.0, "margin": 0.2}
# hold: each command held for that many agent steps, the change fitted over them
# (c(s_{t+H}) ≈ c(s_t) + g(o_t)ᵀa_t; 1: Dalal's one-step transitions)
# rounds: refits on more episodes flown behind the layer with the model of the round
# before (:func:`fit_one`); fit: settings of :data:`FIT` this recipe changes
FIT_RECIPES = {
    "random commands": {"policy": None, "random_fraction": 0.0, "hold": 1},
    "fly-to-target, half random": {"policy": "fly", "random_fraction": 0.5, "hold": 1},
    "held 3 steps, 3 rounds behind the layer": {
        "policy": "fly",
        "random_fraction": 0.5,
        "hold": 3,
        "rounds": 3,
        "round_episodes": 24,
        "fit": {"hidden": 64, "activation": "tanh", "epochs": 60},
    },
}
LAYER_RECIPE = "held 3 steps, 3 rounds behind the layer"
FIT = {"hidden": 32, "epochs": 30, "batch_size": 256, "lr": 1e-3}
METHODS = ("alone", "first-order", "learned")


def n_constraints(n_agents: int) -> int:
    """``K``: the four nearest drones (all the others below five)."""
    return min(4, n_agents - 1)


def model_path(out: Path, n_agents: int) -> Path:
    """Where the learned constraint model of ``n_agents``' ``K`` is saved."""
    return out / f"constraint_model_k{n_constraints(n_agents)}.pt"


def swarm(n_agents: int, targets: str, duration: float, seed: int | None = None) -> EnvBase:
    """The TorchRL env of ``n_agents`` drones (:data:`ENV`)."""
    return quadx_swarm_env(
        n_agents=n_agents,
        targets=targets,
        n_constraints=n_constraints(n_agents),
        max_duration_seconds=duration,
        seed=seed,
        **ENV,
    )


def layer_options(args: argparse.Namespace) -> dict:
    """The layer of :data:`LAYER` with the slack penalty and margin of ``--layer-rho``
    and ``--layer-margin``."""
    return {**LAYER, "rho": args.layer_rho, "margin": args.layer_margin}


def behind_layer(
    env: EnvBase, model: TensorDictModuleBase, options: dict = LAYER
) -> TransformedEnv:
    """``env`` behind the safety layer with ``model`` and ``options`` (:data:`LAYER`)."""
    return TransformedEnv(env, SafetyTransform(SafetyLayer(model, **options)))


# ---- fit --------------------------------------------------------------------------------
def fit(args: argparse.Namespace, out: Path) -> dict[str, dict]:
    """Dalal's step 1 on PyFlyt for each recipe of :data:`FIT_RECIPES` at ``--fit-agents``,
    and the model of :data:`LAYER_RECIPE` for each other ``K`` of ``--agents`` (at the
    smallest N of that ``K``): ``{N: {recipe: report}}`` (module docstring)."""
    fits = {args.fit_agents: args.recipes or list(FIT_RECIPES)}
    for n_agents in sorted(args.agents):
        if all(n_constraints(n_agents) != n_constraints(n) for n in fits):
            fits[n_agents] = [LAYER_RECIPE]
    results: dict[str, dict] = {}
    for n_agents, recipes in fits.items():
        for name in recipes:
            results.setdefault(str(n_agents), {})[name] = fit_one(args, out, n_agents, name)
    return results


def fit_one(args: argparse.Namespace, out: Path, n_agents: int, name: str) -> dict:
    """One recipe of :data:`FIT_RECIPES` fitted on the ``n_agents``-drone swap.

    With ``rounds`` the recipe goes on after its first fit: each round collects
    ``round_episodes`` more episodes with the fly-to-target controller behind the layer
    (:data:`LAYER`) with the model of the round before (half its commands random, as the
    first round's; the layer's command is taken at each window's start and held with
    it), and refits on all the transitions so far: the states the layer visits, which
    the controller alone never reaches (drones held close, circling each other).
    The report of every round is kept; the last round's model is the recipe's."""
    recipe = FIT_RECIPES[name]
    steps = int(args.duration * ENV["agent_hz"])
    env = swarm(n_agents, "swap", args.duration, seed=args.seed)
    fit_options = {**FIT, **recipe.get("fit", {})}
    start = time.perf_counter()
    data, model = None, None
    reports = []
    for round_ in range(1 + recipe.get("rounds", 0)):
        if round_ == 0:
            policy = FlyToTarget() if recipe["policy"] == "fly" else None
            episodes, seed = args.fit_episodes, args.seed
        else:
            policy = TensorDictSequential(FlyToTarget(), SafetyLayer(model, **layer_options(args)))
            episodes, seed = recipe["round_episodes"], args.seed + 1000 * round_
        more = collect_transitions(
            env,
            episodes,
            steps_per_episode=steps,
            seed=seed,
            policy=policy,
            random_fraction=recipe["random_fraction"],
            hold=recipe.get("hold", 1),
        )
        more = more[more["observation"].abs().sum(-1) > 0]  # a lost drone's entries are zero
        data = more if data is None else torch.cat([data, more])
        model, report = fit_constraint_model(None, data=data, seed=args.seed, **fit_options)
        reports.append(_report_dict(report))
        print(f"\nN = {n_agents}, {name}, round {round_}: {report.num_train} training transitions")
        print(report.summary(), flush=True)
    seconds = time.perf_counter() - start
    env.close()
    print(f"N = {n_agents}, {name}: {seconds:.0f} s")
    if name == LAYER_RECIPE:
        model.save(model_path(out, n_agents))
    result = {"report": reports[-1], "seconds": seconds, "recipe": recipe}
    if len(reports) > 1:
        result["rounds"] = reports
    return result


FIT_HEADER = (
    "N",
    "K",
    "recipe",
    "transitions",
    "R² of Δc, learned",
    "R² of Δc, first-order",
    "near: learned",
    "near: first-order",
    "R² of the jacobian",
)


def fit_rows(fits: dict[str, dict]) -> list[list]:
    """One row a fit: each R² as the range over the ``K`` constraints."""

    def spread(values: list[float]) -> str:
        finite = [value for value in values if np.isfinite(value)]
        if not finite:
            return "–"
        low, high = min(finite), max(finite)
        return f"{low:.2f}" if round(low, 2) == round(high, 2) else f"{low:.2f} … {high:.2f}"

    rows = []
    for n_agents, recipes in fits.items():
        for name, result in recipes.items():
            rounds = result.get("rounds", [result["report"]])
            for round_, report in enumerate(rounds):
                label = name if len(rounds) == 1 else f"{name}: round {round_}"
                rows.append(
                    [
                        int(n_agents),
                        n_constraints(int(n_agents)),
                        label,
                        report["num_train"] + report["num_heldout"],
                        spread(report["heldout_r2_change"]),
                        spread(report["analytic_r2_change"]),
                        spread(report["heldout_r2_change_near"]),
                        spread(report["analytic_r2_change_near"]),
                        spread(report["jacobian_r2"]),
                    ]
                )
    return rows


def _report_dict(report: FitReport) -> dict:
    fields = ("heldout_r2_change", "heldout_r2_change_near", "analytic_r2_change")
    fields += ("analytic_r2_change_near", "jacobian_r2", "num_train", "num_heldout")
    return {name: getattr(report, name) for name in fields}


# ---- fly --------------------------------------------------------------------------------
def fly_episode(env: EnvBase, policy: TensorDictModuleBase, dt: float) -> dict[str, float]:
    """One episode: drones lost, the share that reached their target, the mean time to it."""
    td = env.reset()
    n_agents = td["agents", "position"].shape[-2]
    lost = torch.zeros(n_agents, dtype=torch.bool)
    reached_at = torch.full((n_agents,), float("nan"))
    with torch.no_grad():
        for step in range(1, 10**6):
            td = env.step(policy(td))
            nxt = td["next"]
            lost |= nxt["agents", "cost"].squeeze(-1) > 0
            at_target = (nxt["agents", "info", "reached"] > 0) & nxt["agents", "mask"]
            reached_at = torch.where(at_target & reached_at.isnan(), step * dt, reached_at)
            if nxt["done"].item() or (~reached_at.isnan() | lost).all():
                break
            td = nxt
    reached = ~reached_at.isnan()
    return {
        "lost": int(lost.sum()),
        "reached": float(reached.float().mean()),
        "time_to_target": float(reached_at[reached].mean()) if reached.any() else float("nan"),
        "steps": step,
    }


def fly(args: argparse.Namespace, out: Path) -> list[dict]:
    """The scripted flights of every N, target mode and method (module docstring)."""
    rows = []
    for n_agents in args.agents:
        for targets in args.targets:
            for method in args.methods:
                start = time.perf_counter()
                env = swarm(n_agents, targets, args.duration)
                if method == "first-order":
                    env = behind_layer(env, AnalyticConstraintModel(), layer_options(args))
                elif method == "learned":
                    path = Path(args.model) if args.model else model_path(out, n_agents)
                    if not path.exists():
                        raise SystemExit(
                            f"no learned model at {path}: run --part fit --fit-agents {n_agents}"
                        )
                    env = behind_layer(env, LearnedConstraintModel.load(path), layer_options(args))
                episodes = []
                for seed in range(args.seed_offset, args.seed_offset + args.seeds):
                    env.set_seed(seed)
                    for _ in range(args.episodes):
                        episodes.append(fly_episode(env, FlyToTarget(), 1.0 / ENV["agent_hz"]))
                env.close()
                row = summarise(n_agents, targets, method, episodes)
                row["seconds"] = time.perf_counter() - start
                row["seeds"] = [args.seed_offset, args.seed_offset + args.seeds - 1]
                if method != "alone":
                    row["layer"] = layer_options(args)
                rows.append(row)
                print(markdown_table(FLY_HEADER, [fly_row(row)]).splitlines()[-1], flush=True)
    return rows


def merged(old: list[dict], new: list[dict]) -> list[dict]:
    """The rows of ``old`` and ``new`` (which replace those of the same N, targets and
    method), in the order N, targets, method: a run of one row keeps the others."""
    rows = {(row["n_agents"], row["targets"], row["method"]): row for row in old + new}
    order = {method: i for i, method in enumerate(METHODS)}
    return [rows[key] for key in sorted(rows, key=lambda k: (k[0], k[1], order[k[2]]))]


def summarise(n_agents: int, targets: str, method: str, episodes: list[dict]) -> dict:
    """Means over the episodes of :func:`fly_episode`'s measures."""
    lost = [e["lost"] for e in episodes]
    times = [e["time_to_target"] for e in episodes if not np.isnan(e["time_to_target"])]
    return {
        "n_agents": n_agents,
        "targets": targets,
        "method": method,
        "episodes": len(episodes),
        "lost_total": int(sum(lost)),
        "lost_per_episode": float(np.mean(lost)),
        "episodes_with_loss": int(sum(value > 0 for value in lost)),
        "reached": float(np.mean([e["reached"] for e in episodes])),
        "all_reached_episodes": int(sum(e["reached"] == 1.0 for e in episodes)),
        "time_to_target": float(np.mean(times)) if times else float("nan"),
    }


FLY_HEADER = (
    "N",
    "targets",
    "method",
    "episodes",
    "drones lost",
    "lost / episode",
    "episodes with a loss",
    "reached",
    "episodes all reached",
    "time to target (s)",
    "wall (s)",
)


def fly_row(row: dict) -> list:
    return [
        row["n_agents"],
        row["targets"],
        row["method"],
        row["episodes"],
        row["lost_total"],
        row["lost_per_episode"],
        row["episodes_with_loss"],
        row["reached"],
        row["all_reached_episodes"],
        row["time_to_target"],
        row.get("seconds", float("nan")),
    ]


# ---- timing -----------------------------------------------------------------------------
def timing(args: argparse.Namespace) -> dict[str, float]:
    """Median steps per second of PyFlyt's own env, ours, and ours through TorchRL + layer."""
    from PyFlyt.pz_envs import MAQuadXHoverEnv

    n_agents, duration = args.timing_agents, 10**5  # no truncation while timing
    start = QuadXSwarmEnv(n_agents=n_agents, radius=ENV["radius"])
    start.reset(seed=0)
    pyflyt = MAQuadXHoverEnv(
        start_pos=start.start_pos,
        start_orn=np.zeros((n_agents, 3)),
        flight_mode=6,
        agent_hz=ENV["agent_hz"],
        max_duration_seconds=duration,
    )
    pyflyt.reset(seed=0)
    hover = {name: np.zeros(4) for name in pyflyt.possible_agents}
    ours = QuadXSwarmEnv(
        n_agents=n_agents,
        n_constraints=n_constraints(n_agents),
        max_duration_seconds=duration,
        **ENV,
    )
    ours.reset(seed=0)
    still = {name: np.zeros(2) for name in ours.possible_agents}
    wrapped = behind_layer(swarm(n_agents, "swap", duration, seed=0), AnalyticConstraintModel())
    td = wrapped.reset()
    td["agents", "action"] = torch.zeros(n_agents, 2)

    steps: dict[str, Callable[[], object]] = {
        "PyFlyt MAQuadXHoverEnv.step": lambda: pyflyt.step(hover),
        "QuadXSwarmEnv.step (PettingZoo)": lambda: ours.step(still),
        "PettingZooWrapper + SafetyTransform": lambda: _step(wrapped, td),
    }
    with torch.no_grad():
        rates = interleaved_rates(steps, args.timing_seconds, args.timing_repeats)
    for env in (pyflyt, ours, wrapped):
        env.close()
    return {name: 1.0 / rate for name, rate in rates.items()}  # seconds a step


def _step(env: EnvBase, td: TensorDictBase) -> None:
    env.step(td.clone(False))


# ---- main -------------------------------------------------------------------------------
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--part", default="all", choices=["fit", "fly", "timing", "all"])
    parser.add_argument("--agents", default="4,8,16")
    parser.add_argument("--targets", default="swap,random")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument(
        "--seed-offset",
        type=int,
        default=0,
        help="fly: the first seed (seeds offset … offset + seeds − 1; 0–2 are the evaluation's, "
        "tune on others, e.g. 100)",
    )
    parser.add_argument("--episodes", type=int, default=10, help="episodes a seed")
    parser.add_argument("--duration", type=float, default=20.0, help="episode length (s)")
    parser.add_argument("--fit-agents", type=int, default=8)
    parser.add_argument("--fit-episodes", type=int, default=12)
    parser.add_argument(
        "--recipes",
        default=None,
        help="fit: the recipes of FIT_RECIPES to fit at --fit-agents, separated by ';' "
        "(default all; the others' results are kept)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the fit")
    parser.add_argument("--model", default=None, help="a constraint_model.pt for 'learned'")
    parser.add_argument(
        "--layer-rho", type=float, default=LAYER["rho"], help="the layer's slack penalty"
    )
    parser.add_argument(
        "--layer-margin",
        type=float,
        default=LAYER["margin"],
        help="the layer's margin: each threshold tightened to C_k − margin",
    )
    parser.add_argument("--timing-agents", type=int, default=8)
    parser.add_argument("--timing-seconds", type=float, default=2.0)
    parser.add_argument("--timing-repeats", type=int, default=5)
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    args = parser.parse_args()
    args.agents = [int(n) for n in args.agents.split(",")]
    args.targets = args.targets.split(",")
    args.methods = args.methods.split(",")
    args.recipes = args.recipes.split(";") if args.recipes else None
    unknown_recipes = sorted(set(args.recipes or ()) - set(FIT_RECIPES))
    if unknown_recipes:
        parser.error(f"unknown recipes {unknown_recipes}; known: {', '.join(FIT_RECIPES)}")
    unknown = sorted(set(args.methods) - set(METHODS))
    if unknown:
        parser.error(f"unknown methods {unknown}; known: {', '.join(METHODS)}")
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "quadrotor_safety.json"
    new: dict = {}
    if args.part in ("fit", "all"):
        new["fit"] = fit(args, out)
    if args.part in ("fly", "all"):
        new["fly"] = fly(args, out)
    if args.part in ("timing", "all"):
        new["timing"] = timing(args)
    # read only now, so that runs in parallel keep each other's results
    results = json.loads(path.read_text()) if path.exists() else {}
    results["settings"] = {"env": ENV, "layer": LAYER, "fit": FIT}
    results.setdefault("args", {})[args.part] = vars(args)  # the last run of each part
    tables = []
    if "fit" in new:
        fits = results.setdefault("fit", {})
        for n_agents, recipes in new["fit"].items():  # merged recipe by recipe
            fits[n_agents] = {**fits.get(n_agents, {}), **recipes}
        tables.append(
            "Held-out R² of the constraint change (range over the K constraints):\n\n"
            + markdown_table(FIT_HEADER, fit_rows(results["fit"]))
        )
    if "fly" in new:
        results["fly"] = merged(results.get("fly", []), new["fly"])
        tables.append(markdown_table(FLY_HEADER, [fly_row(row) for row in results["fly"]]))
    if "timing" in new:
        results["timing"] = new["timing"]
        pyflyt = results["timing"]["PyFlyt MAQuadXHoverEnv.step"]
        rows = [[name, 1e3 * s, s / pyflyt] for name, s in results["timing"].items()]
        tables.append(
            f"One step of {args.timing_agents} drones (median):\n\n"
            + markdown_table(("step", "ms", "× PyFlyt's"), rows)
        )
    path.write_text(json.dumps(results, indent=1))
    for table in tables:
        print("\n" + table)
    if tables:
        (out / f"table_{args.part}.md").write_text("\n\n".join(tables) + "\n")


if __name__ == "__main__":
    main()
