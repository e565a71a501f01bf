"""Critic scaling in N: the centralized critic against the k-nearest-neighbour critic.

For ``N ∈ {3, 10, 25, 50}`` agents, prints the parameter count and the time of one
forward + backward pass (``value.sum().backward()`` over a minibatch of
``--batch-size`` 1024, the critic's parameter gradients cleared each call; median of
``--repeats`` timed runs, all cells timed in turn within each repeat) of

* the centralized critic (``make_critic("centralized", ...)``: ``Q_i`` on every
  agent's observation and action, ``N (O + A)`` inputs, one MLP per agent),
* the KNN critic (``make_critic("knn", ..., k=K)``: ``Q_i`` on agent ``i`` and its
  ``K = min(3, N − 1)`` nearest agents, ``(K + 1)(O + A)`` inputs, one shared MLP),

both with 2×64 hidden layers and ``A = 2``, once with the observation size of our
navigation scenario at that ``N`` (``ParticleEnv("navigation", n_agents=N)``:
``O = 6N``, so even the KNN input grows with ``N`` there) and once with a fixed
observation size ``--fixed-obs`` (18, the size at ``N = 3``), which shows that the
KNN parameter count does not depend on ``N``. Target: with the fixed observation
size, the KNN parameter count is the same for every ``N`` with ``K = 3``.

With ``--update``, prints instead the time of one whole MADDPG update of the
training command ``train env.n_agents=N critic=knn critic.k=K`` (``--n-agents`` 50,
``--k`` 3, ``--override`` for further config overrides): the algorithm of ``algo``
built from ``conf/`` (``torchrl_safe_marl/algorithms``) and its ``update`` (loss,
backward, clipping, both Adam steps, soft target update) on
a fixed minibatch of ``--batch-size`` transitions of random-action episodes of the
env (wall and CPU time, median of ``--repeats`` updates after one warm-up), with
the number of neighbour searches (``KNNCritic.neighbours`` calls) in one update.

    python -m benchmarks.critic_scaling [--seconds 0.5] [--repeats 3] [--batch-size 1024]
        [--fixed-obs 18] [--max-centralized-agents 50]
    python -m benchmarks.critic_scaling --update [--n-agents 50] [--k 3] [--repeats 3]
        [--batch-size 1024] [--override algo.others_actions=policy ...]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from benchmarks.timing import interleaved_rates, markdown_table
from torchrl_safe_marl.algorithms import ALGORITHMS
from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.modules import KNNCritic, make_critic
from torchrl_safe_marl.training import builders

CONF = Path(__file__).resolve().parents[1] / "conf"

AGENT_COUNTS = (3, 10, 25, 50)
MAX_K = 3
GROUP = "agents"


@dataclass(frozen=True)
class Cell:
    """One critic at one ``N`` and observation size."""

    observation: str  # "navigation" or "fixed"
    n_agents: int
    observation_dim: int
    action_dim: int
    kind: str  # "centralized" or "knn"
    k: int | None

    @property
    def label(self) -> str:
        return f"{self.observation}/{self.kind}/N={self.n_agents}"


def navigation_sizes(n_agents: int) -> tuple[int, int]:
    """Observation and action size of one agent of our navigation scenario."""
    env = ParticleEnv("navigation", n_agents=n_agents)
    observation = env.observation_spec[GROUP, "observation"].shape[-1]
    action = env.full_action_spec[GROUP, "action"].shape[-1]
    return observation, action


def build(cell: Cell) -> TensorDictModuleBase:
    kwargs = {"k": cell.k} if cell.kind == "knn" else {}
    return make_critic(
        cell.kind,
        cell.observation_dim,
        cell.action_dim,
        cell.n_agents,
        group=GROUP,
        num_cells=[64, 64],
        **kwargs,
    )


def forward_backward(
    critic: TensorDictModuleBase, cell: Cell, batch_size: int
) -> Callable[[], None]:
    """One forward and backward pass of ``critic`` on a random minibatch."""
    batch = [batch_size]
    td = TensorDict(
        {
            GROUP: {
                "observation": torch.randn(*batch, cell.n_agents, cell.observation_dim),
                "action": torch.rand(*batch, cell.n_agents, cell.action_dim) * 2 - 1,
                "position": torch.randn(*batch, cell.n_agents, 2),
            }
        },
        batch_size=batch,
    )

    def step() -> None:
        critic.zero_grad(set_to_none=True)
        value = critic(td.copy()).get((GROUP, "state_action_value"))  # [B, N, 1]
        value.sum().backward()

    return step


def update_step(overrides: list[str], batch_size: int, seed: int = 0) -> Callable[[], None]:
    """One MADDPG update of the training run that ``overrides`` configure, on a fixed minibatch."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["logger=none", *overrides])
    torch.manual_seed(seed)
    env = builders.build_env(cfg, seed=seed)
    algorithm = ALGORITHMS[cfg.algo.name](cfg, env)
    with torch.no_grad():
        episodes = env.rollout(cfg.env.max_steps, break_when_any_done=False)  # random actions
    transitions = algorithm.process_batch(episodes)
    if transitions.numel() < batch_size:
        raise SystemExit(
            f"--batch-size {batch_size} is more than the {transitions.numel()} frames of one "
            "episode of every world; raise env.num_envs with --override"
        )
    generator = torch.Generator().manual_seed(seed)
    batch = transitions[torch.randperm(transitions.numel(), generator=generator)[:batch_size]]

    def step() -> None:
        algorithm.update(batch.clone())

    return step


def searches_per_call(step: Callable[[], None]) -> int:
    """How many times ``step`` calls ``KNNCritic.neighbours``, the neighbour search."""
    with mock.patch.object(
        KNNCritic, "neighbours", autospec=True, side_effect=KNNCritic.neighbours
    ) as search:
        step()
    return search.call_count


def update_main(args: argparse.Namespace) -> None:
    """``--update``: the time of one MADDPG update with the KNN critic."""
    overrides = [f"env.n_agents={args.n_agents}", "critic=knn", f"critic.k={args.k}"]
    overrides += args.override
    step = update_step(overrides, args.batch_size)
    searches = searches_per_call(step)  # also the warm-up
    wall, cpu = [], []
    for _ in range(args.repeats):
        wall_start, cpu_start = time.perf_counter(), time.process_time()
        step()
        wall.append(time.perf_counter() - wall_start)
        cpu.append(time.process_time() - cpu_start)
    print(
        f"{' '.join(overrides)}: batch {args.batch_size}, torch threads "
        f"{torch.get_num_threads()}, median of {args.repeats} updates; CPU time is this "
        "process's alone (wall time includes waiting for a core on a loaded machine)\n"
    )
    print(
        markdown_table(
            ("N", "K", "update wall ms", "update CPU ms", "neighbour searches per update"),
            [
                (
                    args.n_agents,
                    args.k,
                    1000.0 * statistics.median(wall),
                    1000.0 * statistics.median(cpu),
                    searches,
                )
            ],
        )
    )


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.5, help="length of one timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per cell (median)")
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--fixed-obs", type=int, default=18, help="the fixed observation size")
    parser.add_argument(
        "--max-centralized-agents",
        type=int,
        default=50,
        help="skip the centralized critic above this N (its input at N=50 is ~3 GB)",
    )
    parser.add_argument(
        "--update", action="store_true", help="time one MADDPG update with the KNN critic instead"
    )
    parser.add_argument("--n-agents", type=int, default=50, help="N of --update")
    parser.add_argument("--k", type=int, default=3, help="K of --update")
    parser.add_argument(
        "--override", nargs="*", default=[], help="further config overrides of --update"
    )
    return parser.parse_args()


def critic_cells(args: argparse.Namespace) -> list[Cell]:
    """Per N, both observation sizes: the centralized critic (up to its limit) and KNN."""
    cells = []
    for n_agents in AGENT_COUNTS:
        observation_dim, action_dim = navigation_sizes(n_agents)
        for observation, size in (("navigation", observation_dim), ("fixed", args.fixed_obs)):
            if n_agents <= args.max_centralized_agents:
                cells.append(Cell(observation, n_agents, size, action_dim, "centralized", None))
            k = min(MAX_K, n_agents - 1)
            cells.append(Cell(observation, n_agents, size, action_dim, "knn", k))
    return cells


def critic_row(
    cell: Cell, cells: list[Cell], rates: dict[str, float], params: dict[Cell, int]
) -> tuple[object, ...]:
    """One table row; a KNN cell's speed-up is against the centralized critic of its N."""
    centralized = next(
        (
            c
            for c in cells
            if c.kind == "centralized"
            and (c.observation, c.n_agents) == (cell.observation, cell.n_agents)
        ),
        None,
    )
    speedup = (
        f"{rates[cell.label] / rates[centralized.label]:.1f}×"
        if cell.kind == "knn" and centralized is not None
        else ""
    )
    return (
        cell.observation,
        cell.n_agents,
        cell.observation_dim,
        cell.kind,
        "" if cell.k is None else cell.k,
        f"{params[cell]:,}",
        1000.0 / rates[cell.label],
        speedup,
    )


def print_parameter_verdict(cells: list[Cell], params: dict[Cell, int], fixed_obs: int) -> None:
    """PASS when KNN's parameter count does not grow with N at a fixed observation size."""
    flat = [c for c in cells if c.observation == "fixed" and c.kind == "knn" and c.k == MAX_K]
    counts = {c.n_agents: params[c] for c in flat}
    ok = len(set(counts.values())) == 1
    listing = ", ".join(f"N={n}: {count:,}" for n, count in counts.items())
    print(
        f"\n{'PASS' if ok else 'MISS'}  KNN (K={MAX_K}) parameter count flat in N at fixed "
        f"O={fixed_obs}: {listing}"
    )
    if any(c.n_agents <= MAX_K for c in cells):
        print(f"      (N ≤ {MAX_K} has fewer than {MAX_K} other agents: K = N − 1 there)")


def forward_backward_table(args: argparse.Namespace) -> None:
    """The forward + backward time of each critic, interleaved, and the parameter verdict."""
    cells = critic_cells(args)
    critics = {cell: build(cell) for cell in cells}
    params = {cell: sum(p.numel() for p in critic.parameters()) for cell, critic in critics.items()}
    steps = {cell.label: forward_backward(critics[cell], cell, args.batch_size) for cell in cells}
    wall, cpu = time.perf_counter(), time.process_time()
    rates = interleaved_rates(steps, args.seconds, args.repeats)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu

    order = sorted(cells, key=lambda c: (c.observation != "navigation", c.kind, c.n_agents))
    print(
        f"batch {args.batch_size}, 2×64 hidden, A = {cells[0].action_dim}, "
        f"torch threads {torch.get_num_threads()}, median of {args.repeats} runs of "
        f"{args.seconds:g} s per cell; this process used {100 * cpu / wall:.0f}% of one core "
        "while timing (less than 100%: outside load on the shared machine)\n"
    )
    print(
        markdown_table(
            (
                "observation",
                "N",
                "O",
                "critic",
                "K",
                "parameters",
                "fwd+bwd ms (median)",
                "KNN speed-up vs centralized",
            ),
            [critic_row(cell, cells, rates, params) for cell in order],
        )
    )
    print_parameter_verdict(cells, params, args.fixed_obs)


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    if args.update:
        update_main(args)
    else:
        forward_backward_table(args)


if __name__ == "__main__":
    main()
