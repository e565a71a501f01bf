"""Env throughput: our batched particle world against mpe2's simple_spread_v4.

Without ``--overhead``, prints env-steps/s and agent-steps/s (medians of repeated
timed runs) of

* ours through the TorchRL interface (``ParticleEnv.step_and_maybe_reset``) for
  ``B ∈ {1, 16, 256, 1024}`` worlds and ``N ∈ {3, 10, 50}`` agents,
* ours through the PettingZoo parallel adapter (one world),
* mpe2 ``simple_spread_v4`` through its PettingZoo parallel API and through TorchRL's
  ``PettingZooWrapper``,

all with uniformly random actions, in the same run, with ratios to mpe2's parallel
API at the same ``N``, then the peak memory of ours at ``B=1024, N=50`` (measured in
a fresh process). Targets: ``B=256, N=3`` at least 100× mpe2's parallel API; our
PettingZoo adapter at ``B=1`` no slower than mpe2; peak memory under 1 GiB.

With ``--overhead``, prints instead what the TorchRL interface costs on top of the
physics at ``B=256`` worlds, per step in ms: the physics alone
(``ParticleSimulator.step``, its worlds reset every ``max_steps`` steps as the env's
are), the full env through ``step_and_maybe_reset`` (what TorchRL's collectors call)
with the constraints computed and without (``ParticleEnv(..., constraints=False)``),
and a do-nothing ``EnvBase`` with the same specs (TorchRL's own cost per step), and
what the env adds to those two, ``(env − physics − do-nothing) / physics``.
Medians of interleaved repeats, in the process's CPU time by default (what other
processes on a shared machine take does not count; ``--clock wall`` for wall-clock
time). Targets, on the env without constraints: env/physics at most 2.5× at ``N=3``
and 1.5× at ``N=50``.

    python -m benchmarks.env_throughput [--seconds 1.0] [--repeats 3]
    python -m benchmarks.env_throughput --overhead [--seconds 0.3] [--repeats 7] [--clock cpu]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from benchmarks.timing import interleaved_rates, markdown_table, rate
from torchrl_safe_marl.envs import ParticleEnv, parallel_env
from torchrl_safe_marl.envs.simulator import ParticleSimulator

ROOT = Path(__file__).resolve().parents[1]  # where ``benchmarks`` imports from
BATCH_SIZES = (1, 16, 256, 1024)
AGENT_COUNTS = (3, 10, 50)


def ours_torchrl(num_envs: int, n_agents: int, seconds: float, repeats: int) -> float:
    env = ParticleEnv("navigation", num_envs=num_envs, n_agents=n_agents, seed=0)
    action_spec = env.full_action_spec["agents", "action"]
    state = {"td": env.reset()}

    def step() -> None:
        td = state["td"]
        td["agents", "action"] = action_spec.rand()
        _, state["td"] = env.step_and_maybe_reset(td)

    return rate(step, seconds, repeats) * num_envs


def pettingzoo_parallel(env, seconds: float, repeats: int) -> float:
    env.reset(seed=0)
    spaces = {agent: env.action_space(agent) for agent in env.possible_agents}

    def step() -> None:
        if not env.agents:
            env.reset()
        env.step({agent: spaces[agent].sample() for agent in env.agents})

    return rate(step, seconds, repeats)


def mpe2_env(n_agents: int):
    from mpe2 import simple_spread_v4

    return simple_spread_v4.parallel_env(N=n_agents, continuous_actions=True, max_cycles=25)


def mpe2_torchrl(n_agents: int, seconds: float, repeats: int) -> float:
    from torchrl.envs import PettingZooWrapper

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = PettingZooWrapper(env=mpe2_env(n_agents))
    action_spec = env.full_action_spec["agent", "action"]
    state = {"td": env.reset()}

    def step() -> None:
        td = state["td"]
        td["agent", "action"] = action_spec.rand()
        _, state["td"] = env.step_and_maybe_reset(td)

    return rate(step, seconds, repeats)


def interleaved_ratio(
    ours: Callable[[], float], n_agents: int, seconds: float, rounds: int = 5
) -> float:
    """Median over rounds of ``ours()`` / mpe2's parallel API, timed mpe2, ours, mpe2.

    The table's cells are timed one after another, so load that changes during the run
    skews their ratios; the targets are checked on these interleaved measurements.
    """
    ratios = []
    for _ in range(rounds):
        before = pettingzoo_parallel(mpe2_env(n_agents), seconds, 1)
        mine = ours()
        after = pettingzoo_parallel(mpe2_env(n_agents), seconds, 1)
        ratios.append(mine / ((before + after) / 2))
    return statistics.median(ratios)


def peak_memory_child(num_envs: int, n_agents: int, steps: int) -> None:
    """Run in a fresh process: peak RSS growth of stepping ``B`` worlds, printed as JSON."""
    torch.set_num_threads(1)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    env = ParticleEnv("navigation", num_envs=num_envs, n_agents=n_agents, seed=0)
    td = env.reset()
    for _ in range(steps):
        td["agents", "action"] = env.full_action_spec["agents", "action"].rand()
        _, td = env.step_and_maybe_reset(td)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"peak_mib": after / 1024, "growth_mib": (after - before) / 1024}))


def peak_memory(num_envs: int, n_agents: int) -> dict[str, float]:
    code = (
        "from benchmarks import env_throughput; "
        f"env_throughput.peak_memory_child({num_envs}, {n_agents}, 30)"
    )
    command = [sys.executable, "-c", code]
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


OVERHEAD_CASES = (("navigation", 3), ("navigation", 10), ("navigation", 50), ("uav", 50))
OVERHEAD_TARGETS = {3: 2.5, 50: 1.5}  # N → the most env/physics may be, without constraints
CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}


class DoNothingEnv(EnvBase):
    """An :class:`EnvBase` with another env's specs whose steps compute nothing.

    ``_step`` and ``_reset`` put prebuilt tensors into new tensordicts (the least an
    env hands out), truncating the episodes every ``max_steps`` steps like the env, so
    that ``step_and_maybe_reset`` takes the same paths: what is left is TorchRL's cost.
    """

    batch_locked = True

    def __init__(self, like: ParticleEnv) -> None:
        super().__init__(batch_size=like.batch_size, device=like.device)
        self.observation_spec = like.full_observation_spec.clone()
        self.action_spec = like.full_action_spec.clone()
        self.reward_spec = like.full_reward_spec.clone()
        self.done_spec = like.full_done_spec.clone()
        self.max_steps = like.simulator.max_steps
        self._steps = 0
        self._reset_td = like.full_observation_spec.zero().update(like.full_done_spec.zero())
        self._next_td = self._reset_td.clone().update(like.full_reward_spec.zero())
        self._last_td = self._next_td.clone()  # the step that ends the episodes
        for key in like.done_keys:
            if key[-1] != "terminated":
                self._last_td[key] = torch.ones_like(self._last_td[key])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._steps = 0
        return _new_tensordicts(self._reset_td)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._steps += 1
        return _new_tensordicts(self._last_td if self._steps >= self.max_steps else self._next_td)

    def _step_proc_data(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict  # as ParticleEnv's: every key already has its spec's shape

    def _set_seed(self, seed: int | None) -> None:
        pass


def _new_tensordicts(td: TensorDictBase) -> TensorDict:
    """New (nested) tensordicts over ``td``'s tensors, built without checks as envs do."""
    entries = {
        key: _new_tensordicts(value) if isinstance(value, TensorDictBase) else value
        for key, value in td.items()
    }
    return TensorDict._new_unsafe(entries, batch_size=td.batch_size, device=td.device)


def env_stepper(env: EnvBase, action: torch.Tensor) -> Callable[[], None]:
    """One ``step_and_maybe_reset`` per call, continuing from the last, as a collector does."""
    state = {"td": env.reset()}

    def step() -> None:
        td = state["td"]
        td["agents", "action"] = action
        _, state["td"] = env.step_and_maybe_reset(td)

    return step


def overhead_row(
    scenario: str,
    n_agents: int,
    num_envs: int,
    seconds: float,
    repeats: int,
    clock: Callable[[], float],
) -> list[tuple]:
    """Physics, env (constraints on and off) and do-nothing env ms per step, interleaved."""
    simulator = ParticleSimulator(scenario, num_envs, seed=0, n_agents=n_agents)
    simulator.reset()

    def physics() -> None:
        _, terminated, truncated = simulator.step(numpy_action)
        if (terminated | truncated).all():  # new episodes, as the env's: states alike
            simulator.reset()

    envs = {
        flag: ParticleEnv(scenario, num_envs=num_envs, n_agents=n_agents, seed=0, constraints=flag)
        for flag in (True, False)
    }
    action = envs[True].full_action_spec["agents", "action"].rand()  # [B, N, A]
    numpy_action = action.numpy().astype(np.float64)
    steps = {
        "physics": physics,
        "env": env_stepper(envs[True], action),
        "env, no constraints": env_stepper(envs[False], action),
        "do-nothing": env_stepper(DoNothingEnv(envs[True]), action),
        "do-nothing, no constraints": env_stepper(DoNothingEnv(envs[False]), action),
    }
    # each repeat times every step once, in turn; the ratios are taken within a repeat
    repeat_ms = []
    for _ in range(repeats):
        rates = interleaved_rates(steps, seconds, 1, clock)
        repeat_ms.append({name: 1e3 / rate for name, rate in rates.items()})
    ms = {name: statistics.median(run[name] for run in repeat_ms) for name in steps}

    def median_ratio(name: str, minus: str | None = None) -> float:
        return statistics.median(
            (run[name] - (run[minus] + run["physics"] if minus else 0.0)) / run["physics"]
            for run in repeat_ms
        )

    rows = []
    for constraints, suffix in ((False, ", no constraints"), (True, "")):
        ratio = median_ratio("env" + suffix)
        target = OVERHEAD_TARGETS.get(n_agents) if not constraints else None
        verdict = "" if target is None else ("PASS" if ratio <= target else "MISS")
        rows.append(
            (
                scenario,
                n_agents,
                num_envs,
                "on" if constraints else "off",
                ms["physics"],
                ms["env" + suffix],
                ms["do-nothing" + suffix],
                f"{median_ratio('env' + suffix, minus='do-nothing' + suffix):.2f}×",
                f"{ratio:.2f}×",
                "" if target is None else f"≤ {target}×",
                verdict,
            )
        )
    return rows


def overhead(seconds: float, repeats: int, clock_name: str) -> None:
    clock = CLOCKS[clock_name]
    rows = []
    for scenario, n_agents in OVERHEAD_CASES:
        rows += overhead_row(scenario, n_agents, 256, seconds, repeats, clock)
    header = (
        "scenario",
        "N",
        "B",
        "constraints",
        "physics ms",
        "env ms",
        "do-nothing EnvBase ms",
        "(env − physics − do-nothing) / physics",
        "env / physics",
        "target",
        "",
    )
    print(markdown_table(header, rows))
    print(
        f"\n{clock_name} time per step, medians of {repeats} interleaved repeats of {seconds} s "
        "(ratios: medians of the ratios within a repeat)"
    )


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="length of one timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per cell (median)")
    parser.add_argument("--mpe2-max-agents", type=int, default=50, help="skip mpe2 above this N")
    parser.add_argument(
        "--overhead",
        action="store_true",
        help="print the TorchRL interface's cost against the physics instead",
    )
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="cpu",
        help="--overhead's clock: this process's CPU time (robust to other load) or wall time",
    )
    return parser.parse_args()


def throughput_rows(
    seconds: float, repeats: int, mpe2_max_agents: int
) -> tuple[list[tuple[str, int, int, float]], dict[int, float]]:
    """(env, B, N, env-steps/s) per env and size, and mpe2's parallel API rate per N."""
    rows, reference = [], {}
    for n_agents in AGENT_COUNTS:
        if n_agents <= mpe2_max_agents:
            reference[n_agents] = pettingzoo_parallel(mpe2_env(n_agents), seconds, repeats)
            rows.append(("mpe2 parallel API", 1, n_agents, reference[n_agents]))
            rows.append(
                (
                    "mpe2 via TorchRL PettingZooWrapper",
                    1,
                    n_agents,
                    mpe2_torchrl(n_agents, seconds, repeats),
                )
            )
        ours_pz = pettingzoo_parallel(
            parallel_env("navigation", n_agents=n_agents), seconds, repeats
        )
        rows.append(("ours, PettingZoo adapter", 1, n_agents, ours_pz))
        for num_envs in BATCH_SIZES:
            rows.append(
                (
                    "ours, TorchRL ParticleEnv",
                    num_envs,
                    n_agents,
                    ours_torchrl(num_envs, n_agents, seconds, repeats),
                )
            )
    return rows, reference


def throughput_table(rows: list[tuple[str, int, int, float]], reference: dict[int, float]) -> str:
    """The rows with agent-steps/s and each row's ratio to mpe2's parallel API at its N."""
    table = []
    for name, num_envs, n_agents, env_steps in rows:
        ratio = env_steps / reference[n_agents] if n_agents in reference else float("nan")
        table.append((name, num_envs, n_agents, env_steps, env_steps * n_agents, f"{ratio:.2f}×"))
    return markdown_table(
        ("env", "B", "N", "env-steps/s", "agent-steps/s", "vs mpe2 parallel"), table
    )


def print_throughput_checks(seconds: float, peak_mib: float) -> None:
    """PASS/MISS on the interleaved ratios against mpe2 and on the peak memory."""
    checks = [
        (
            "B=256, N=3 ≥ 100× mpe2 parallel API (interleaved, median of 5 rounds)",
            interleaved_ratio(lambda: ours_torchrl(256, 3, seconds, 1), 3, seconds),
            100.0,
        ),
        (
            "PettingZoo adapter at B=1, N=3 ≥ 1× mpe2 (interleaved, median of 5 rounds)",
            interleaved_ratio(
                lambda: pettingzoo_parallel(parallel_env("navigation", n_agents=3), seconds, 1),
                3,
                seconds,
            ),
            1.0,
        ),
    ]
    print()
    for label, ratio, target in checks:
        print(f"{'PASS' if ratio >= target else 'MISS'}  {label}: {ratio:.1f}×")
    print(
        f"{'PASS' if peak_mib < 1024 else 'MISS'}  peak memory at B=1024, N=50 < 1 GiB: "
        f"{peak_mib:.0f} MiB"
    )


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    np.random.seed(0)
    if args.overhead:
        overhead(args.seconds, args.repeats, args.clock)
        return
    rows, reference = throughput_rows(args.seconds, args.repeats, args.mpe2_max_agents)
    print(throughput_table(rows, reference))
    memory = peak_memory(1024, 50)
    print(
        f"\npeak RSS at B=1024, N=50: {memory['peak_mib']:.0f} MiB "
        f"(growth over the process after imports: {memory['growth_mib']:.0f} MiB)"
    )
    print_throughput_checks(args.seconds, memory["peak_mib"])


if __name__ == "__main__":
    main()
