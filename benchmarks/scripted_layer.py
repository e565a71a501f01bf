"""The safety layer under a scripted policy that flies every UAV straight at its target.

The hardest case for a layer on the 3-D ``uav`` task: every UAV converges on its
target and none yields (:class:`~torchrl_safe_marl.envs.scripted.TargetSeekingUAVController`).
For each setting, ``worlds`` worlds run one 25-step episode from the same initial
states (seed ``seed``), plain and behind each layer; measured per setting:

* collisions per episode (summed over UAVs and steps, the env's ``collisions``) and
  the share of the plain run's collisions removed;
* progress toward the targets, the mean over UAVs of (initial − final distance),
  relative to the plain run's;
* the layer's milliseconds per env step (all worlds at once).

Targets on ``N = 5`` and ``N = 10``: at least 99 % fewer collisions with the analytic
model while the UAVs keep at least 80 % of the plain run's progress. Used by
``python -m benchmarks.safety --part scripted``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential

from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.envs.scripted import TargetSeekingUAVController
from torchrl_safe_marl.safety import AnalyticConstraintModel, SafetyLayer

COLLISION_REDUCTION, PROGRESS_KEPT = 0.99, 0.8
LayerFactory = Callable[[ParticleEnv], SafetyLayer]


@dataclass
class Outcome:
    """One setting's episode statistics."""

    collisions: float  # per episode
    progress: float  # mean initial − final distance to target
    layer_ms: float  # per env step, 0 without a layer


def analytic_layer(solver: str = "qp", iterations: int = 1, margin: float = 0.05) -> LayerFactory:
    """The analytic model linearized at the proposal, soft QP (ρ = 100)."""

    def build(env: ParticleEnv) -> SafetyLayer:
        model = AnalyticConstraintModel(actuator=env.scenario.actuator())
        return SafetyLayer(
            model, solver=solver, soft=True, rho=100.0, margin=margin, iterations=iterations
        )

    return build


def fly(env: ParticleEnv, layer: SafetyLayer | None, seed: int, steps: int = 25) -> Outcome:
    """One episode in every world of ``env`` from the initial states of ``seed``."""
    env.set_seed(seed)
    controller = TargetSeekingUAVController()
    timed = 0.0

    class Timed(TensorDictModuleBase):
        in_keys, out_keys = [], []

        def forward(self, td):
            nonlocal timed
            start = time.perf_counter()
            out = layer(td)
            timed += time.perf_counter() - start
            return out

    policy = controller if layer is None else TensorDictSequential(controller, Timed())
    with torch.no_grad():
        rollout = env.rollout(steps, policy, break_when_any_done=False, auto_reset=True)
    info = rollout["next", "agents", "info"]
    start = rollout["agents", "info", "distance"][:, 0]
    return Outcome(
        collisions=info["collisions"].sum().item() / env.num_envs,
        progress=(start - info["distance"][:, -1]).mean().item(),
        layer_ms=1000 * timed / steps,
    )


def scripted_table(
    settings: dict[str, dict],
    layers: dict[str, LayerFactory],
    worlds: int = 64,
    seed: int = 1,
) -> tuple[str, list[tuple[bool, str]]]:
    """The markdown table of every setting (env kwargs) and layer, and the target checks.

    Args:
        settings: name → ``ParticleEnv("uav", …)`` keyword arguments.
        layers: name → layer factory; names starting with ``analytic`` are checked
            against the targets.
        worlds: worlds per setting.
        seed: seed of the initial states.
    """
    lines = [
        "| setting | layer | collisions / episode | collisions removed | progress kept "
        "| layer ms / step |",
        "|---|---|---|---|---|---|",
    ]
    checks = []
    for setting, kwargs in settings.items():
        env = ParticleEnv("uav", num_envs=worlds, seed=seed, **kwargs)
        plain = fly(env, None, seed)
        lines.append(f"| {setting} | none | {plain.collisions:.2f} | – | – | – |")
        for name, factory in layers.items():
            outcome = fly(env, factory(env), seed)
            removed = 1.0 - outcome.collisions / plain.collisions if plain.collisions else 1.0
            kept = outcome.progress / plain.progress
            lines.append(
                f"| {setting} | {name} | {outcome.collisions:.3f} | {100 * removed:.1f} % "
                f"| {100 * kept:.0f} % | {outcome.layer_ms:.1f} |"
            )
            if name.startswith("analytic") and kwargs.get("n_agents") in (5, 10):
                met = removed >= COLLISION_REDUCTION and kept >= PROGRESS_KEPT
                checks.append(
                    (
                        met,
                        f"{setting}, {name}: ≥ {100 * COLLISION_REDUCTION:.0f} % fewer collisions "
                        f"({100 * removed:.1f} %) keeping ≥ {100 * PROGRESS_KEPT:.0f} % of the "
                        f"progress ({100 * kept:.0f} %)",
                    )
                )
    return "\n".join(lines), checks
