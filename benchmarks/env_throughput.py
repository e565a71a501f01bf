"""Env throughput: our batched particle world against mpe2's simple_spread_v4.

Prints env-steps/s and agent-steps/s (medians of repeated timed runs) of

* ours through the TorchRL interface (``ParticleEnv.step_and_maybe_reset``) for
  ``B ∈ {1, 16, 256, 1024}`` worlds and ``N ∈ {3, 10, 50}`` agents,
* ours through the PettingZoo parallel adapter (one world),
* mpe2 ``simple_spread_v4`` through its PettingZoo parallel API and through TorchRL's
  ``PettingZooWrapper``,

all with uniformly random actions, in the same run, with ratios to mpe2's parallel
API at the same ``N``, then the peak memory of ours at ``B=1024, N=50`` (measured in
a fresh process). Targets: ``B=256, N=3`` at least 100× mpe2's parallel API; our
PettingZoo adapter at ``B=1`` no slower than mpe2; peak memory under 1 GiB.

    python benchmarks/env_throughput.py [--seconds 1.0] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from timing import markdown_table, rate  # noqa: E402

from torchrl_safe_marl.envs import ParticleEnv, parallel_env  # noqa: E402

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
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
        f"import env_throughput; env_throughput.peak_memory_child({num_envs}, {n_agents}, 30)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="length of one timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per cell (median)")
    parser.add_argument("--mpe2-max-agents", type=int, default=50, help="skip mpe2 above this N")
    args = parser.parse_args()
    torch.set_num_threads(1)
    np.random.seed(0)

    rows, reference = [], {}
    for n_agents in AGENT_COUNTS:
        if n_agents <= args.mpe2_max_agents:
            reference[n_agents] = pettingzoo_parallel(
                mpe2_env(n_agents), args.seconds, args.repeats
            )
            rows.append(("mpe2 parallel API", 1, n_agents, reference[n_agents]))
            rows.append(
                (
                    "mpe2 via TorchRL PettingZooWrapper",
                    1,
                    n_agents,
                    mpe2_torchrl(n_agents, args.seconds, args.repeats),
                )
            )
        ours_pz = pettingzoo_parallel(
            parallel_env("navigation", n_agents=n_agents), args.seconds, args.repeats
        )
        rows.append(("ours, PettingZoo adapter", 1, n_agents, ours_pz))
        for num_envs in BATCH_SIZES:
            rows.append(
                (
                    "ours, TorchRL ParticleEnv",
                    num_envs,
                    n_agents,
                    ours_torchrl(num_envs, n_agents, args.seconds, args.repeats),
                )
            )

    table = []
    for name, num_envs, n_agents, env_steps in rows:
        ratio = env_steps / reference[n_agents] if n_agents in reference else float("nan")
        table.append((name, num_envs, n_agents, env_steps, env_steps * n_agents, f"{ratio:.2f}×"))
    print(
        markdown_table(("env", "B", "N", "env-steps/s", "agent-steps/s", "vs mpe2 parallel"), table)
    )

    memory = peak_memory(1024, 50)
    print(
        f"\npeak RSS at B=1024, N=50: {memory['peak_mib']:.0f} MiB "
        f"(growth over the process after imports: {memory['growth_mib']:.0f} MiB)"
    )

    checks = [
        (
            "B=256, N=3 ≥ 100× mpe2 parallel API (interleaved, median of 5 rounds)",
            interleaved_ratio(lambda: ours_torchrl(256, 3, args.seconds, 1), 3, args.seconds),
            100.0,
        ),
        (
            "PettingZoo adapter at B=1, N=3 ≥ 1× mpe2 (interleaved, median of 5 rounds)",
            interleaved_ratio(
                lambda: pettingzoo_parallel(
                    parallel_env("navigation", n_agents=3), args.seconds, 1
                ),
                3,
                args.seconds,
            ),
            1.0,
        ),
    ]
    print()
    for label, ratio, target in checks:
        print(f"{'PASS' if ratio >= target else 'MISS'}  {label}: {ratio:.1f}×")
    print(
        f"{'PASS' if memory['peak_mib'] < 1024 else 'MISS'}  peak memory at B=1024, N=50 < 1 GiB: {memory['peak_mib']:.0f} MiB"
    )


if __name__ == "__main__":
    main()
