"""Training throughput against the number of agents, N = 3 … 50, and the env's and the
safety layer's cost per agent-step, N = 8 … 1,024.

``--per-agent-step`` prints the second table: swarm navigation at constant density
(``env=swarm``, local observations of the 4 nearest agents, the constraints on the 6
nearest), for each N ``512 // N`` worlds (one from N = 512 on), timed in one
process with every N in turn within each repeat (:func:`timing.interleaved_rates`),
so that a burst of load falls on all of them:

* env agent-steps/s: ``step_and_maybe_reset`` under random actions, constraints and
  their jacobians included, N × worlds × steps/s;
* layer agent-steps/s: the analytic safety layer (per-agent QP, soft, margin 0.02)
  on the env's own tensordicts, N × worlds × calls/s.

Targets: at N = 1,024 both at least 1/2 of N = 8's (a flat cost per agent-step).

    python -m benchmarks.agent_scaling --per-agent-step [--agents 8,64,256,1024]
        [--density 0.5] [--seconds 1] [--repeats 7]

Every N runs the same settings: cooperative navigation with local observations (the
3 nearest other agents and the 3 nearest landmarks, ``env.num_agent_neighbors=3
env.num_landmark_neighbors=3``, so the observation size does not depend on N), the
k-nearest-neighbour critic with ``K = 3`` (``K < N``: 2 at N = 3), the default run's schedule, networks and
worlds, and a replay buffer of ``--buffer-size`` frames. For each N, in a process of
its own (so that its peak memory is its own), our training round
(``benchmarks/train_throughput.py``'s ``build_ours`` and ``BudgetedRun``: collect,
store, anneal, update, exactly as ``train.py``'s loop) runs for ``--seconds`` of
training after a warm-up, and reports, as medians over its rounds:

* training frames/s (whole rounds: collection, storing and the updates) and
  gradient steps/s (the updates alone, minibatch sampling included);
* env agent-steps/s (N × frames/s of the env alone through ``step_and_maybe_reset``
  under random actions, what a collector calls);
* peak resident memory of the process (``ru_maxrss``).

The Ns run in turn, ``--repeats`` times (N = 3, 5, …, 50, then again), and the table
gives the medians over repeats, so that load on a shared machine falls on all of them
alike. Target: at N = 50, training frames/s at least 3/50 of the N = 3 figure (an
agent-step costs no more at N = 50 than at N = 3).

    python -m benchmarks.agent_scaling [--agents 3,5,10,25,50] [--seconds 30]
        [--repeats 2] [--buffer-size 100000] [--device cpu] [--override ...]

``--device cuda`` puts the networks and the update on the GPU (the numpy env stays on
the CPU).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from benchmarks.timing import interleaved_rates, markdown_table
from benchmarks.train_throughput import BudgetedRun, build_ours
from torchrl_safe_marl.envs.groups import base_env
from torchrl_safe_marl.training import builders

ROOT = Path(__file__).resolve().parents[1]  # where ``benchmarks`` imports from
TARGET_SHARE = 3 / 50  # N=50's frames/s against N=3's: flat cost per agent-step
PER_AGENT_STEP_SHARE = 1 / 2  # N=1,024's agent-steps/s against N=8's, env and layer
AGENT_STEPS_PER_CALL = 512  # worlds × agents of one timed call at N ≤ 512


def settings(n_agents: int, args: argparse.Namespace) -> list[str]:
    """The Hydra overrides of one N: the same for every N but the count itself."""
    return [
        "env=navigation",
        f"env.n_agents={n_agents}",
        "env.num_agent_neighbors=3",
        "env.num_landmark_neighbors=3",
        "critic=knn",
        f"critic.k={min(3, n_agents - 1)}",  # K < N: two at N = 3
        f"buffer.size={args.buffer_size}",
        f"device={args.device}",
        "collector.total_frames=1_000_000_000",
        "collector.init_random_frames=0",
        "eval.episodes=2",
        "logger=none",
        "progress_bar=false",
        *args.override,
    ]


def env_agent_steps_per_s(env, seconds: float) -> float:
    """N × frames/s of ``step_and_maybe_reset`` under random actions."""
    td = env.reset()
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        _, td = env.step_and_maybe_reset(env.rand_action(td))
        steps += 1
    n_agents = td["agents", "observation"].shape[-2]
    return steps * env.batch_size.numel() * n_agents / elapsed


def measure_one(n_agents: int, args: argparse.Namespace) -> dict[str, float]:
    """One N in this process: the training round's rates, the env's, the peak memory."""
    from hydra import compose, initialize

    torch.set_num_threads(args.threads)
    with initialize(version_base="1.3", config_path="../conf"):
        cfg = compose(config_name="config", overrides=settings(n_agents, args))
    loop = build_ours(cfg)
    loop.evaluate = lambda: float("nan")  # throughput only
    options = {
        "eval_every": float("inf"),
        "updates_per_batch": cfg.train.updates_per_batch,
        "init_random_frames": 0,
        "batch_size": cfg.buffer.batch_size,
    }
    run = BudgetedRun(loop, seconds=args.warm_up + args.seconds, **options)
    while not run.done:
        run.run_round()
    rounds, elapsed = [], 0.0
    for round_ in run.result.rounds:  # the rounds after the warm-up
        elapsed += round_.round_s
        if elapsed > args.warm_up and round_.updates:
            rounds.append(round_)
    loop.collector.shutdown()
    env = base_env(builders.build_env(cfg, seed=cfg.seed))
    return {
        "frames_per_s": statistics.median(r.frames / r.round_s for r in rounds),
        "updates_per_s": statistics.median(r.updates / r.update_s for r in rounds),
        "env_agent_steps_per_s": env_agent_steps_per_s(env, args.env_seconds),
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "observation_dim": env.observation_spec["agents", "observation"].shape[-1],
    }


def measure_in_subprocess(n_agents: int, argv: list[str]) -> dict[str, float]:
    """:func:`measure_one` in a fresh process (its own peak memory), read from its JSON."""
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks.agent_scaling", *argv, "--one", str(n_agents)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise SystemExit(f"N={n_agents} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def env_and_layer_steps(n_agents: int, density: float) -> tuple[Callable, Callable, int]:
    """A timed env step and a timed layer call at ``n_agents``, and their agent-steps."""
    from torchrl_safe_marl.envs import ParticleEnv
    from torchrl_safe_marl.safety import AnalyticConstraintModel, SafetyLayer

    num_envs = max(1, AGENT_STEPS_PER_CALL // n_agents)
    env = ParticleEnv(
        "swarm", num_envs=num_envs, n_agents=n_agents, density=density, seed=0, max_steps=256
    )
    state = {"td": env.reset()}
    for _ in range(20):  # into the episode: agents moving, constraints active
        _, state["td"] = env.step_and_maybe_reset(env.rand_action(state["td"]))
    layer = SafetyLayer(AnalyticConstraintModel(), solver="qp", soft=True, margin=0.02)
    proposal = env.rand_action(state["td"].clone())

    def env_step() -> None:
        _, state["td"] = env.step_and_maybe_reset(env.rand_action(state["td"]))

    def layer_call() -> None:
        layer(proposal.clone(False))

    return env_step, layer_call, num_envs * n_agents


def per_agent_step_table(args: argparse.Namespace) -> None:
    """The env's and the layer's agent-steps/s at every N, in one process, interleaved."""
    torch.set_num_threads(1)
    counts = [int(n) for n in args.agents.split(",")]
    steps, agent_steps = {}, {}
    for n_agents in counts:
        env_step, layer_call, agent_steps[n_agents] = env_and_layer_steps(n_agents, args.density)
        steps[("env", n_agents)], steps[("layer", n_agents)] = env_step, layer_call
    rates = interleaved_rates(steps, args.seconds, args.repeats, clock=time.process_time)
    per_agent = {key: rate * agent_steps[key[1]] for key, rate in rates.items()}
    print(
        f"\nswarm, density {args.density:g}, local observations (4 agents), constraints on the "
        f"6 nearest, one thread, medians of {args.repeats} interleaved repeats of "
        f"{args.seconds:g} s\n"
    )
    header = ["N", "worlds", "env agent-steps/s", "layer agent-steps/s"]
    rows = [
        [n, agent_steps[n] // n, per_agent[("env", n)], per_agent[("layer", n)]] for n in counts
    ]
    print(markdown_table(header, rows))
    low, high = counts[0], counts[-1]
    for part in ("env", "layer"):
        share = per_agent[(part, high)] / per_agent[(part, low)]
        verdict = "PASS" if share >= PER_AGENT_STEP_SHARE else "MISS"
        print(
            f"{verdict}  {part}: N={high} agent-steps/s {share:.2f} of N={low}'s "
            f"(target ≥ {PER_AGENT_STEP_SHARE:.2f})"
        )


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="3,5,10,25,50", help="comma-separated N")
    parser.add_argument("--seconds", type=float, default=30.0, help="training seconds per N")
    parser.add_argument("--warm-up", type=float, default=5.0, help="training seconds first")
    parser.add_argument("--env-seconds", type=float, default=3.0, help="env-alone seconds")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--override", nargs="*", default=[], help="extra Hydra overrides")
    parser.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument(
        "--per-agent-step", action="store_true", help="the env and layer table, N = 8 … 1,024"
    )
    parser.add_argument("--density", type=float, default=0.5, help="swarm density (per-agent-step)")
    args = parser.parse_args()
    if args.per_agent_step:
        if args.agents == parser.get_default("agents"):
            args.agents = "8,64,256,1024"
        if args.seconds == parser.get_default("seconds"):
            args.seconds = 1.0
        if args.repeats == parser.get_default("repeats"):
            args.repeats = 7
    return args


def training_table(args: argparse.Namespace) -> None:
    """Training and env-alone rates per N, each N in a fresh process, medians of repeats."""
    counts = [int(n) for n in args.agents.split(",")]
    forwarded = [
        f"--seconds={args.seconds}",
        f"--warm-up={args.warm_up}",
        f"--env-seconds={args.env_seconds}",
        f"--buffer-size={args.buffer_size}",
        f"--device={args.device}",
        f"--threads={args.threads}",
        *(["--override", *args.override] if args.override else []),
    ]
    results: dict[int, list[dict[str, float]]] = {n: [] for n in counts}
    for repeat in range(args.repeats):
        for n_agents in counts:
            results[n_agents].append(measure_in_subprocess(n_agents, forwarded))
            print(f"repeat {repeat + 1}/{args.repeats}, N={n_agents}: {results[n_agents][-1]}")

    def median(n_agents: int, name: str) -> float:
        return statistics.median(r[name] for r in results[n_agents])

    print(
        f"\nnavigation, local observations (3 agents, 3 landmarks), KNN critic K=3, "
        f"device {args.device}, {args.seconds:g} s of training per N, medians of "
        f"{args.repeats} repeats\n"
    )
    header = [
        "N",
        "observation size",
        "training frames/s",
        "agent-steps/s in training",
        "gradient steps/s",
        "env agent-steps/s",
        "peak memory MB",
    ]
    rows = [
        [
            n_agents,
            int(median(n_agents, "observation_dim")),
            median(n_agents, "frames_per_s"),
            n_agents * median(n_agents, "frames_per_s"),
            median(n_agents, "updates_per_s"),
            median(n_agents, "env_agent_steps_per_s"),
            median(n_agents, "peak_mb"),
        ]
        for n_agents in counts
    ]
    print(markdown_table(header, rows))
    if 3 in results and 50 in results:
        share = median(50, "frames_per_s") / median(3, "frames_per_s")
        verdict = "PASS" if share >= TARGET_SHARE else "MISS"
        print(
            f"\n{verdict}  N=50 training frames/s ≥ 3/50 of N=3's: {share:.3f} of it "
            f"(target ≥ {TARGET_SHARE:.3f})"
        )


def main() -> None:
    args = parse_args()
    if args.per_agent_step:
        per_agent_step_table(args)
    elif args.one is not None:
        print(json.dumps(measure_one(args.one, args)))
    else:
        training_table(args)


if __name__ == "__main__":
    main()
