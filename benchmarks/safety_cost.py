"""Cost of the safety layer: projections per second, and its share of a training round.

Two measurements:

* **Projections per second** of the functions of
  ``torchrl_safe_marl/safety/projection.py`` on ``--rows`` agent-rows (B·N, 1e4 by
  default) with K=4 constraints and A=2 actions (the obstacles scenario's sizes),
  float32: Dalal et al.'s closed form (proposition 1), the exact box QP with hard
  and with soft constraints (ρ = 100), and the joint projection of the N=3 agents of
  each world (soft, two pair constraints per agent). The problems are random with a
  stated active fraction: each constraint is violated at the policy's action ã
  independently with probability 0.025 (``sparse``: about 10 % of the agent-rows
  have an active constraint) or 0.5 (``dense``: about 94 %), and every problem has a
  strictly feasible action inside the box, so the hard QP exists. All
  (regime, method) cells are timed in turn within each of ``--repeats`` rounds of
  ``--seconds`` each (medians over the rounds), so that outside load on a shared
  machine falls on all of them alike.
* **The layer's share of a training round** with Safe-MADDPG as the app runs it
  (``safety=learned``: learned g(o; w_k) fitted first, QP, soft), on navigation
  (N=3, K=2) and obstacles (N=3, K=4) with the default run's sizes, built with
  the app's ``Experiment`` from the Hydra config, a round run by its
  ``collect`` and ``train_round`` as ``torchrl_safe_marl/train.py`` runs one
  (collection with the policy, the algorithm's ``process_batch`` into the buffer, the
  noise schedule, the gradient updates of the round and the policy weight update,
  the episode and safety statistics; evaluation, logging and checkpoints left out). The layer's calls (the constraint model and the projection)
  are timed by forward hooks on the layer inside every round. Rounds of the same
  run with ``safety=off`` (MADDPG) are interleaved with them, for the overhead.
  Target: the layer takes under 15 % of a round.

The closed form handles one constraint and not the box, so its result can violate
the others (the table's max violation); the soft QP leaves a violation where a
multiplier would exceed ρ.

    python -m benchmarks.safety_cost [--rows 10000] [--seconds 1] [--repeats 5]
        [--rounds 20] [--envs navigation,obstacles] [--override key=value ...]
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, open_dict
from tensordict import TensorDictBase
from torch import Tensor

from benchmarks.timing import Stopwatch, interleaved_rates, markdown_table
from torchrl_safe_marl.safety.projection import (
    ProjectionResult,
    closed_form_projection,
    joint_constraint_matrix,
    joint_projection,
    qp_projection,
)
from torchrl_safe_marl.training.experiment import Experiment
from torchrl_safe_marl.training.metrics import (
    completed_episodes,
    mean_of,
    safety_stats,
)

ROOT = Path(__file__).resolve().parents[1]
REGIMES = {"sparse": 0.025, "dense": 0.5}  # probability that a constraint is active at ã
N_AGENTS, N_CONSTRAINTS, N_PAIRS, N_ACTIONS = 3, 4, 2, 2
RHO = 100.0
TARGET_SHARE = 0.15
SAFE_OVERRIDES = ["safety=learned"]


# ------------------------------------------------------------------ projections per second


@dataclass
class Problems:
    """Projection problems of ``E`` worlds of ``N`` agents, ``K`` constraints each.

    ``partner`` is ``-1`` everywhere for per-agent problems; for coupled ones the first
    pair constraints of agent ``i`` couple it to the other agents, read as
    ``c + g_ikᵀa_i − g_ikᵀa_j`` (the joint projection's default partner jacobian).
    """

    action: Tensor  # [E, N, A]
    constraint: Tensor  # [E, N, K]
    jacobian: Tensor  # [E, N, K, A]
    partner: Tensor  # [E, N, K] int64
    active: Tensor  # [E, N, K] bool, c + (linearized change at ã) > 0

    def flat(self) -> tuple[Tensor, Tensor, Tensor]:
        """The per-agent view ``[E·N, A]``, ``[E·N, K]``, ``[E·N, K, A]``."""
        return (
            self.action.flatten(0, 1),
            self.constraint.flatten(0, 1),
            self.jacobian.flatten(0, 1),
        )


def _linear(jacobian: Tensor, partner: Tensor, action: Tensor) -> Tensor:
    """The linearized change of every constraint at the joint action, ``[E, N, K]``."""
    matrix = joint_constraint_matrix(jacobian, partner, -jacobian)  # [E, NK, NA]
    return (matrix @ action.flatten(1).unsqueeze(-1)).view(partner.shape)


def random_problems(
    rows: int, active_fraction: float, coupled: bool, seed: int, dtype=torch.float32
) -> Problems:
    """Feasible random problems on about ``rows`` agent-rows with a given active fraction.

    ``ã`` is uniform in the box ``[-1, 1]^A`` and a point ``z`` uniform in
    ``[-0.9, 0.9]^A`` (per agent) is made strictly feasible; each constraint is active
    at ``ã`` with probability ``active_fraction``: its value ``c`` is drawn between
    ``−L(ã)`` and ``−L(z)`` (``L`` the linearized change, its sign flipped where
    needed), the others below both. Constraint threshold ``C = 0``.
    """
    gen = torch.Generator().manual_seed(seed)
    n_envs = math.ceil(rows / N_AGENTS)
    shape = (n_envs, N_AGENTS, N_CONSTRAINTS)

    def uniform(*size: int) -> Tensor:
        return torch.rand(*size, generator=gen, dtype=torch.float64)

    scale = 0.05 + uniform(*shape, 1)
    jacobian = torch.randn(*shape, N_ACTIONS, generator=gen, dtype=torch.float64) * scale
    partner = torch.full(shape, -1, dtype=torch.long)
    if coupled:
        agent = torch.arange(N_AGENTS).view(N_AGENTS, 1)
        offset = torch.arange(1, N_PAIRS + 1).view(1, N_PAIRS)
        partner[..., :N_PAIRS] = (agent + offset) % N_AGENTS
    action = uniform(n_envs, N_AGENTS, N_ACTIONS) * 2 - 1
    inside = (uniform(n_envs, N_AGENTS, N_ACTIONS) * 2 - 1) * 0.9
    active = uniform(*shape) < active_fraction
    sign = torch.where(
        active & (_linear(jacobian, partner, action) < _linear(jacobian, partner, inside)),
        -1.0,
        1.0,
    )
    jacobian = jacobian * sign.unsqueeze(-1)
    at_action, at_inside = _linear(jacobian, partner, action), _linear(jacobian, partner, inside)
    between = -at_action + uniform(*shape) * (at_action - at_inside)
    below = -torch.maximum(at_action, at_inside) - uniform(*shape) * scale.squeeze(-1)
    constraint = torch.where(active, between, below)
    return Problems(
        action.to(dtype),
        constraint.to(dtype),
        jacobian.to(dtype),
        partner,
        at_action + constraint > 0,
    )


def projections(per_agent: Problems, joint: Problems) -> dict[str, Callable[[], ProjectionResult]]:
    """The projections measured, each a call on the whole batch of problems."""
    action, constraint, jacobian = per_agent.flat()
    return {
        "closed form (Dalal prop. 1)": lambda: closed_form_projection(action, constraint, jacobian),
        "QP, hard": lambda: qp_projection(action, constraint, jacobian, soft=False),
        f"QP, soft (ρ={RHO:g})": lambda: qp_projection(
            action, constraint, jacobian, soft=True, rho=RHO
        ),
        f"joint QP, N={N_AGENTS}, soft": lambda: joint_projection(
            joint.action, joint.constraint, joint.jacobian, joint.partner, soft=True, rho=RHO
        ),
    }


@dataclass
class ProjectionRate:
    """Median throughput of one projection in one regime."""

    regime: str
    method: str
    rows: int
    rows_active: float  # share of agent-rows with at least one active constraint
    rows_per_s: float
    max_violation: float  # max linearized violation of the result (hard constraints)
    iterations: int


def problem_sets(rows: int, seed: int = 0) -> dict[str, tuple[Problems, Problems]]:
    """Per-agent and coupled problems of every regime."""
    return {
        regime: (
            random_problems(rows, fraction, coupled=False, seed=seed),
            random_problems(rows, fraction, coupled=True, seed=seed + 1),
        )
        for regime, fraction in REGIMES.items()
    }


def projection_rates(
    rows: int, seconds: float, repeats: int, seed: int = 0
) -> list[ProjectionRate]:
    """Projections per second of every method in every regime, timed interleaved."""
    steps, sizes = {}, {}
    for regime, (per_agent, joint) in problem_sets(rows, seed).items():
        for method, step in projections(per_agent, joint).items():
            steps[regime, method] = step
            sizes[regime, method] = joint if method.startswith("joint") else per_agent
    rates = interleaved_rates(steps, seconds, repeats)
    results = []
    for (regime, method), step in steps.items():
        problems, out = sizes[regime, method], step()
        n_rows = problems.active.shape[0] * problems.active.shape[1]
        results.append(
            ProjectionRate(
                regime=regime,
                method=method,
                rows=n_rows,
                rows_active=problems.active.any(-1).float().mean().item(),
                rows_per_s=rates[regime, method] * n_rows,
                max_violation=out.violation.max().item(),
                iterations=out.iterations,
            )
        )
    return results


# --------------------------------------------------------- share of a training round


@dataclass
class RoundTimes:
    """Wall-clock seconds of the parts of one training round."""

    round_s: float
    collect_s: float
    update_s: float
    layer_s: float
    intervention_rate: float


class TrainingRound:
    """One round of the app's :class:`Experiment` at a time, with its parts timed.

    With a safety layer, forward hooks time every call of the layer (its constraint
    model and projection) within the round; the algorithm's gradient steps are timed
    around its ``update``.
    """

    def __init__(self, cfg: DictConfig) -> None:
        if cfg.collector.get("kind", "sync") != "sync":
            raise ValueError("the layer is timed in this process: use the in-process collector")
        self.experiment = Experiment(cfg)
        algorithm = self.experiment.algorithm
        self.group = algorithm.agents.group
        self.layer, self.update = Stopwatch(), Stopwatch()
        if algorithm.safety is not None:
            algorithm.safety.register_forward_pre_hook(self._layer_starts)
            algorithm.safety.register_forward_hook(self._layer_ends)
        untimed_update = algorithm.update

        def timed_update(data: TensorDictBase) -> dict[str, float]:
            with self.update:
                return untimed_update(data)

        algorithm.update = timed_update

    def _layer_starts(self, *_: object) -> None:
        self.layer.__enter__()

    def _layer_ends(self, *_: object) -> None:
        self.layer.__exit__()

    def run(self) -> RoundTimes:
        """Collect a batch, then store it and, once the buffer is ready, run the round's updates."""
        whole, collect = Stopwatch(), Stopwatch()
        layer_before, update_before = self.layer.seconds, self.update.seconds
        with whole:
            with collect:
                batch = self.experiment.collect()
            self.experiment.train_round(batch)
            mean_of(completed_episodes(batch, self.group))
            stats = safety_stats(batch, self.group)
        return RoundTimes(
            round_s=whole.seconds,
            collect_s=collect.seconds,
            update_s=self.update.seconds - update_before,
            layer_s=self.layer.seconds - layer_before,
            intervention_rate=stats.get("intervention_rate", float("nan")),
        )

    def close(self) -> None:
        self.experiment.close()


def compose_config(overrides: list[str]) -> DictConfig:
    """``conf/config.yaml`` with ``overrides``, no logger."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["logger=none", "progress_bar=false", *overrides])
    with open_dict(cfg):
        cfg.run_dir = tempfile.mkdtemp(prefix="safety_cost_")  # the fitted constraint model
    return cfg


@dataclass
class RoundShare:
    """Medians over the timed rounds of each setting."""

    name: str
    rounds: list[RoundTimes]

    def median(self, field: str) -> float:
        return statistics.median(getattr(r, field) for r in self.rounds)

    @property
    def layer_share(self) -> float:
        return statistics.median(r.layer_s / r.round_s for r in self.rounds)


def layer_share(overrides: list[str], rounds: int) -> dict[str, RoundShare]:
    """Safe-MADDPG and MADDPG rounds, interleaved, after warm-up rounds that fill the buffer.

    ``overrides`` apply to both runs, except those of ``safety`` (Safe-MADDPG only).
    Random warm-up frames are turned off (``collector.init_random_frames=0``) so that
    every timed round is collected by the policy, through the layer, and trains.
    """
    base = ["collector.init_random_frames=0", *overrides]
    shared = [o for o in base if not o.lstrip("+~").startswith("safety")]
    settings = {
        "Safe-MADDPG (" + " ".join(SAFE_OVERRIDES) + ")": compose_config([*SAFE_OVERRIDES, *base]),
        "MADDPG (safety=off)": compose_config(["safety=off", *shared]),
    }
    loops = {name: TrainingRound(cfg) for name, cfg in settings.items()}
    cfg = next(iter(settings.values()))
    warmup = math.ceil(cfg.buffer.batch_size / cfg.collector.frames_per_batch) + 1
    results = {name: RoundShare(name, []) for name in loops}
    try:
        for _ in range(warmup):
            for loop in loops.values():
                loop.run()
        for _ in range(rounds):
            for name, loop in loops.items():
                results[name].rounds.append(loop.run())
    finally:
        for loop in loops.values():
            loop.close()
    return results


# ----------------------------------------------------------------------------- main


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=10_000, help="agent-rows B·N per call")
    parser.add_argument("--seconds", type=float, default=1.0, help="time per cell and round")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved rounds (median)")
    parser.add_argument("--rounds", type=int, default=20, help="timed training rounds each")
    parser.add_argument("--envs", default="navigation,obstacles", help="envs of the rounds")
    parser.add_argument(
        "--override", nargs="*", default=[], help="extra Hydra overrides of both runs"
    )
    return parser.parse_args()


def projection_table(rows: int, seconds: float, repeats: int) -> None:
    """Each projection method's rate per regime of active constraints."""
    print(
        f"projections: {rows} agent-rows per call, K={N_CONSTRAINTS}, A={N_ACTIONS}, "
        f"float32, medians of {repeats} interleaved rounds of {seconds:g} s\n",
        flush=True,
    )
    rates = projection_rates(rows, seconds, repeats)
    print(
        markdown_table(
            (
                "regime",
                "rows with an active constraint",
                "method",
                "projections/s (agent-rows)",
                "ms per call",
                "dual iterations",
                "max violation",
            ),
            [
                (
                    r.regime,
                    f"{100 * r.rows_active:.0f} %",
                    r.method,
                    r.rows_per_s,
                    1000 * r.rows / r.rows_per_s,
                    r.iterations,
                    f"{r.max_violation:.1e}",
                )
                for r in rates
            ],
        )
    )


def training_round_table(
    envs: list[str], override: list[str], rounds: int
) -> list[tuple[str, float, float]]:
    """Timed training rounds per env and setting; (env, layer share, round overhead) per env."""
    cfg = compose_config([*SAFE_OVERRIDES, *override])
    print(
        f"\ntraining rounds: {cfg.env.num_envs} worlds, {cfg.collector.frames_per_batch} "
        f"frames and {cfg.train.updates_per_batch} updates of batch {cfg.buffer.batch_size} "
        f"per round; safety: model={cfg.safety.model} solver={cfg.safety.solver} "
        f"soft={cfg.safety.soft}; {rounds} rounds of each setting, interleaved (medians)\n",
        flush=True,
    )
    rows, checks = [], []
    for env in envs:
        shares = layer_share([f"env={env}", *override], rounds)
        for s in shares.values():
            rate = s.median("intervention_rate")
            rows.append(
                (
                    env,
                    s.name,
                    s.median("round_s"),
                    s.median("collect_s"),
                    s.median("update_s"),
                    s.median("layer_s"),
                    f"{100 * s.layer_share:.1f} %",
                    "–" if math.isnan(rate) else rate,
                )
            )
        safe, plain = shares.values()
        overhead = safe.median("round_s") / plain.median("round_s") - 1
        checks.append((env, safe.layer_share, overhead))
    header = (
        "env",
        "setting",
        "round s",
        "collection s",
        "updates s",
        "safety layer s",
        "layer share of the round",
        "intervention rate",
    )
    print(markdown_table(header, rows))
    return checks


def print_round_verdicts(checks: list[tuple[str, float, float]]) -> None:
    """PASS when the safety layer takes less than the target share of a training round."""
    for env, share, overhead in checks:
        print(
            f"{'PASS' if share < TARGET_SHARE else 'MISS'}  {env}: safety layer share of a "
            f"training round < {100 * TARGET_SHARE:.0f} %: {100 * share:.1f} % "
            f"(Safe-MADDPG round {100 * overhead:+.0f} % against MADDPG's)"
        )


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)

    projection_table(args.rows, args.seconds, args.repeats)
    checks = training_round_table(args.envs.split(","), args.override, args.rounds)
    print()
    print_round_verdicts(checks)


if __name__ == "__main__":
    main()
