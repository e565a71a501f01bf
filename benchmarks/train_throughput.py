"""Training throughput: our MADDPG loop against TorchRL's multi-agent DDPG tutorial loop.

Runs two training loops on cooperative navigation with 3 agents in the same
process, interleaved round by round (the loop with less training time so far takes
the next round, so outside load on a shared machine falls on both alike), each
for a fixed wall-clock budget of training time (``--seconds``; evaluation pauses
its clock):

* **ours**: the parts of the app's ``Experiment`` (``training/experiment.py``) built
  from the Hydra config (``conf/config.yaml`` composed with ``hydra.compose``;
  batched ``ParticleEnv`` with ``env.num_envs`` worlds, the ``MADDPG`` algorithm:
  ``MADDPGLoss`` with the centralized critic, Gaussian exploration, its
  ``process_batch`` and ``update``);
* **reference**: TorchRL's own parts as in its multi-agent DDPG tutorial
  (``multiagent_competitive_ddpg``): mpe2 ``simple_spread_v4`` (one world, N=3,
  continuous actions, 25 steps) in ``PettingZooWrapper``, a ``MultiAgentMLP`` actor
  with ``TanhModule``, ``AdditiveGaussianModule``, a centralized ``MultiAgentMLP``
  critic (``centralized=True, share_params=False``) on the concatenated
  observation and action, ``DDPGLoss``, ``SoftUpdate``, two Adam optimisers, a
  ``Collector`` and a ``TensorDictReplayBuffer`` over a ``LazyTensorStorage``.

Both loops use the same skeleton (collect a batch → ``buffer.extend`` (ours: what
the algorithm's ``process_batch`` keeps, as ``train.py`` does) →
the noise's annealing step → ``--updates-per-batch`` gradient steps on minibatches of
``--batch-size`` → ``collector.update_policy_weights_()``), the same schedule,
networks (ReLU MLPs of ``algo.num_cells`` / ``critic.num_cells``), γ, τ, learning
rates, gradient clipping, exploration σ schedule (all from ``conf/``) and random
warm-up frames (none by default: training starts once the buffer holds a minibatch,
as in the tutorial); the reference follows the tutorial in its update (one backward
and clipping per loss) and its loss (``DDPGLoss`` with ``delay_value=True`` and no
target actor; every agent's action recomputed by the current actors in the actor
loss).

Measured for each loop, as medians over its rounds: collection frames/s (time
inside the collector only, rounds collected by the policy), gradient updates/s
(time inside the update steps, minibatch sampling included) and overall frames/s
(whole rounds with updates: collection + updates + the rest, at the schedule's
update-to-data ratio); and the deterministic evaluation reward
(reward summed over agents and steps, mean over ``--eval-episodes`` episodes) at
the start, every ``--eval-every`` seconds of training and at the end of the budget.
Ours is evaluated with ``training/metrics.py``'s ``evaluate`` on a batched env of
``--eval-episodes`` worlds; the reference with its actor under
``ExplorationType.DETERMINISTIC`` on a separate ``PettingZooWrapper`` env. The two
envs compute the same reward (our navigation scenario is mpe2's simple_spread with
``local_ratio`` 0.5), so the rewards compare. Targets: ours ≥ 10× the reference in
overall frames/s and ≥ 3× in updates/s; ours reaches ``--target-reward`` (−35)
within the budget.

    python -m benchmarks.train_throughput [--seconds 60] [--eval-every 10]
        [--frames-per-batch 1000] [--updates-per-batch 100] [--batch-size 1024]
        [--num-envs 50] [--init-random-frames 0] [--profile-steps 0]
        [--override critic=knn critic.k=2 ...]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

import torch
from hydra import compose, initialize
from omegaconf import DictConfig

from benchmarks.budgeted_runs import BudgetedRun, LoopResult, TrainingLoop, run_interleaved
from benchmarks.timing import interleaved_rates, markdown_table
from benchmarks.tutorial_ddpg import REFERENCE_GROUP, build_reference
from benchmarks.update_floor import bare_gradient_step
from torchrl_safe_marl.training.experiment import Experiment

__all__ = ["BudgetedRun", "build_ours", "build_reference", "main"]


def compose_config(args: argparse.Namespace) -> DictConfig:
    """``conf/config.yaml`` with the benchmark's schedule and batch size."""
    overrides = [
        f"train.updates_per_batch={args.updates_per_batch}",
        f"collector.frames_per_batch={args.frames_per_batch}",
        f"collector.init_random_frames={args.init_random_frames}",
        "collector.total_frames=1_000_000_000",  # the wall-clock budget ends the run
        f"env.num_envs={args.num_envs}",
        f"buffer.batch_size={args.batch_size}",
        f"eval.episodes={args.eval_episodes}",
        f"seed={args.seed}",
        "logger=none",
        "progress_bar=false",
        "run_dir=unused",  # nothing is written: no logger, no checkpoint
        *args.override,
    ]
    with initialize(version_base="1.3", config_path="../conf"):
        return compose(config_name="config", overrides=overrides)


def build_ours(cfg: DictConfig) -> TrainingLoop:
    """Our training parts: the app's :class:`Experiment`, as ``train.py`` builds it."""
    experiment = Experiment(cfg)
    algorithm = experiment.algorithm
    return TrainingLoop(
        name="ours",
        collector=experiment.collector,
        buffer=experiment.buffer,
        stored=algorithm.process_batch,
        update=algorithm.update,
        after_collection=algorithm.after_collection,
        after_updates=algorithm.after_updates,
        evaluate=lambda: experiment.evaluate()["episode_reward"],
    )


def profile_updates(loops: list[TrainingLoop], steps: int, top: int = 30) -> list[str]:
    """cProfile of ``steps`` gradient steps of each loop, by own time.

    The loops take their steps in turn, on minibatches sampled beforehand from their
    buffers, so that outside load falls on all of them alike.
    """
    profilers = [cProfile.Profile() for _ in loops]
    batches = [[loop.buffer.sample() for _ in range(steps + 1)] for loop in loops]
    for loop, loop_batches in zip(loops, batches):
        loop.update(loop_batches[-1])  # warm-up
    for step in range(steps):
        for loop, profiler, loop_batches in zip(loops, profilers, batches):
            profiler.enable()
            loop.update(loop_batches[step])
            profiler.disable()
    reports = []
    for profiler in profilers:
        out = io.StringIO()
        pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(top)
        reports.append(out.getvalue())
    return reports


def update_rates(
    loops: dict[str, TrainingLoop], cfg: DictConfig, seconds: float, repeats: int
) -> dict[str, float]:
    """Gradient steps per second of each loop and of the bare-torch floor, interleaved.

    Each loop steps on one minibatch sampled beforehand from its buffer, so only the
    update is timed; the floor (``update_floor.py``) does the same arithmetic with
    networks of the same sizes and no library code around it.
    """
    any_loop = next(iter(loops.values()))
    sample = any_loop.buffer.sample()
    group = REFERENCE_GROUP if sample.get(REFERENCE_GROUP, None) is not None else "agents"
    n_obs = sample.get((group, "observation")).shape[-1]
    n_act = sample.get((group, "action")).shape[-1]
    steps = {}
    for name, loop in loops.items():
        batch = loop.buffer.sample()
        steps[name] = lambda loop=loop, batch=batch: loop.update(batch)
    steps["bare torch floor"] = bare_gradient_step(
        cfg.env.n_agents,
        n_obs,
        n_act,
        cfg.buffer.batch_size,
        list(cfg.critic.num_cells),
        gamma=cfg.algo.gamma,
        tau=cfg.algo.tau,
        lr=cfg.algo.lr_critic,
        max_grad_norm=cfg.algo.max_grad_norm,
    )
    return interleaved_rates(steps, seconds, repeats)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="training time per loop")
    parser.add_argument("--eval-every", type=float, default=10.0, help="seconds between evals")
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--frames-per-batch", type=int, default=1000)
    parser.add_argument("--updates-per-batch", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--num-envs", type=int, default=50, help="worlds of our batched env")
    parser.add_argument(
        "--init-random-frames",
        type=int,
        default=0,
        help="uniformly random frames before the first update, in both loops (0: train from "
        "the first round with a full minibatch, as the tutorial does; conf's default is 10000)",
    )
    parser.add_argument("--target-reward", type=float, default=-35.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--loops", choices=("both", "ours", "reference"), default="both", help="which loops to run"
    )
    parser.add_argument(
        "--update-repeats",
        type=int,
        default=5,
        help="after the runs, time the update alone against the bare-torch floor (0: skip)",
    )
    parser.add_argument(
        "--profile-steps",
        type=int,
        default=0,
        help="after the runs, cProfile this many gradient steps of each loop",
    )
    parser.add_argument(
        "--override", nargs="*", default=[], help="extra Hydra overrides for ours (and sizes)"
    )
    return parser.parse_args()


def print_schedule(args: argparse.Namespace, cfg: DictConfig) -> None:
    """The schedule both loops train on, and what differs between them."""
    print(
        f"schedule: {args.updates_per_batch} updates per {args.frames_per_batch} frames, "
        f"batch {args.batch_size}, {args.init_random_frames} random frames first, "
        f"{args.seconds:g} s of training per loop, torch threads {torch.get_num_threads()}; "
        f"ours: {cfg.env.num_envs} worlds, critic={cfg.critic.kind} "
        f"(share_params={cfg.critic.share_params}), others_actions={cfg.algo.others_actions}; "
        f"both: actor share_params={cfg.algo.share_params}, reference critic share_params=False\n",
        flush=True,
    )


def train_loops(args: argparse.Namespace, loops: dict[str, TrainingLoop]) -> dict[str, LoopResult]:
    """Each loop's budgeted run, interleaved, and the wall clock and CPU share they took."""
    runs = {
        name: BudgetedRun(
            loop,
            seconds=args.seconds,
            eval_every=args.eval_every,
            updates_per_batch=args.updates_per_batch,
            init_random_frames=args.init_random_frames,
            batch_size=args.batch_size,
        )
        for name, loop in loops.items()
    }
    wall, cpu = time.perf_counter(), time.process_time()
    run_interleaved(list(runs.values()))
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(
        f"{wall:.0f} s wall clock; this process used {100 * cpu / wall:.0f}% of one core "
        "(less than 100%: outside load on the shared machine slowed both loops alike)"
    )
    return {name: run.result for name, run in runs.items()}


def results_table(results: dict[str, LoopResult]) -> str:
    """One row per loop, and the ratio ours / reference where both ran."""
    header = (
        "loop",
        "train s",
        "frames",
        "updates",
        "training rounds",
        "collection frames/s",
        "updates/s",
        "overall frames/s (training rounds)",
        "final eval reward",
    )
    rows = [
        (
            r.name,
            r.train_s,
            r.frames,
            r.updates,
            r.training_rounds,
            r.collect_fps,
            r.updates_per_s,
            r.overall_fps,
            r.final_reward,
        )
        for r in results.values()
    ]
    if "ours" in results and "reference" in results:
        ours, ref = results["ours"], results["reference"]
        rows.append(
            (
                "ratio ours / reference",
                "",
                "",
                "",
                "",
                f"{ours.collect_fps / ref.collect_fps:.1f}×",
                f"{ours.updates_per_s / ref.updates_per_s:.2f}×",
                f"{ours.overall_fps / ref.overall_fps:.1f}×",
                "",
            )
        )
    return markdown_table(header, rows)


def curve_table(results: dict[str, LoopResult]) -> str:
    """Every evaluation checkpoint of every loop."""
    curve = [
        (r.name, c.train_s, c.frames, c.updates, c.reward)
        for r in results.values()
        for c in r.checkpoints
    ]
    return markdown_table(("loop", "train s", "frames", "updates", "eval reward"), curve)


def print_verdicts(results: dict[str, LoopResult], target_reward: float) -> None:
    """PASS/MISS on the throughput ratios and on reaching ``target_reward`` first."""
    both = "ours" in results and "reference" in results
    if both:
        ours, ref = results["ours"], results["reference"]
        checks = [
            ("overall frames/s ≥ 10× the reference", ours.overall_fps / ref.overall_fps, 10.0),
            ("updates/s ≥ 3× the reference", ours.updates_per_s / ref.updates_per_s, 3.0),
        ]
        for label, ratio, target in checks:
            print(f"{'PASS' if ratio >= target else 'MISS'}  {label}: {ratio:.2f}×")
    for result in results.values():
        reached = result.first_reaching(target_reward)
        best = max(c.reward for c in result.checkpoints)
        status = (
            f"reaches {target_reward:g} after {reached.train_s:.0f} s ({reached.frames} frames)"
            if reached
            else f"does not reach {target_reward:g} in {result.train_s:.0f} s (best {best:.1f})"
        )
        print(f"      {result.name}: {status}")
    if both:
        ours_reached = ours.first_reaching(target_reward)
        ref_reached = ref.first_reaching(target_reward)
        ok = ours_reached is not None and (
            ref_reached is None or ours_reached.train_s < ref_reached.train_s
        )
        print(
            f"{'PASS' if ok else 'MISS'}  ours reaches {target_reward:g} within the budget "
            "before the reference does"
        )


def print_update_floor(loops: dict[str, TrainingLoop], cfg: DictConfig, repeats: int) -> None:
    """The update alone on a fixed minibatch, against the bare-torch floor."""
    rates = update_rates(loops, cfg, seconds=2.0, repeats=repeats)
    floor = rates["bare torch floor"]
    rows = [(name, value, f"{value / floor:.2f}×") for name, value in rates.items()]
    print(f"\nupdate only, on a fixed minibatch (median of {repeats} interleaved 2-s rounds):")
    print(markdown_table(("update", "updates/s", "of the floor"), rows))
    if "reference" in loops:
        reference = rates["reference"]
        print(
            f"the floor is {floor / reference:.2f}× the reference: no implementation of "
            "these networks at this batch size gets much further above the reference"
        )


def print_profiles(loops: dict[str, TrainingLoop], steps: int) -> None:
    for loop, report in zip(loops.values(), profile_updates(list(loops.values()), steps)):
        print(f"\ncProfile of {steps} gradient steps, {loop.name}:")
        print(report)


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)

    cfg = compose_config(args)
    builds = {"ours": build_ours, "reference": build_reference}
    names = ("ours", "reference") if args.loops == "both" else (args.loops,)
    print_schedule(args, cfg)
    loops = {name: builds[name](cfg) for name in names}
    results = train_loops(args, loops)
    print()
    print(results_table(results))
    print()
    print(curve_table(results))
    print()
    print_verdicts(results, args.target_reward)
    if args.update_repeats:
        print_update_floor(loops, cfg, args.update_repeats)
    if args.profile_steps:
        print_profiles(loops, args.profile_steps)


if __name__ == "__main__":
    main()
