"""Budgeted training runs: a training loop run round by round for a wall-clock budget.

A :class:`TrainingLoop` holds the parts one run needs (its collector, buffer, gradient
step, exploration bookkeeping and evaluation); :class:`BudgetedRun` runs it one round at
a time (collect a batch → ``buffer.extend`` → the noise's annealing step → the gradient
steps on minibatches → ``collector.update_policy_weights_()``), evaluating every
``eval_every`` seconds of training, and records each round's timings and the
evaluations in a :class:`LoopResult`; :func:`run_interleaved` advances several runs so
that outside load on a shared machine falls on all of them alike. Used by
``train_throughput.py`` and ``agent_scaling.py``.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from dataclasses import dataclass, field

from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer

from benchmarks.timing import Stopwatch


@dataclass
class TrainingLoop:
    """The parts one budgeted run needs.

    ``stored`` picks what of a collected batch goes to the buffer, ``update`` is one
    gradient step on a minibatch, ``after_collection(batch)`` and
    ``after_updates(buffer)`` the exploration's bookkeeping, and ``evaluate`` the mean
    deterministic episode reward.
    """

    name: str
    collector: Collector
    buffer: TensorDictReplayBuffer
    stored: Callable[[TensorDictBase], TensorDictBase]
    update: Callable[[TensorDictBase], object]
    after_collection: Callable[[TensorDictBase], None]
    after_updates: Callable[[TensorDictReplayBuffer], None]
    evaluate: Callable[[], float]


@dataclass
class Checkpoint:
    """The deterministic evaluation reward after ``train_s`` seconds of training."""

    train_s: float
    frames: int
    updates: int
    reward: float


@dataclass
class Round:
    """One collected batch and, after the random warm-up, its gradient steps."""

    frames: int
    collect_s: float
    updates: int
    update_s: float
    round_s: float  # collection + updates + buffer, exploration and weight bookkeeping
    policy: bool  # collected by the policy (not the random warm-up)


@dataclass
class LoopResult:
    """Rounds, timings and evaluations of one budgeted run.

    Rates are medians over rounds (the machine is shared, so a slow round from a
    burst of outside load moves a median less than a total): collection over the
    rounds collected by the policy, updates/s and overall frames/s over the rounds
    with gradient steps.
    """

    name: str
    rounds: list[Round] = field(default_factory=list)
    checkpoints: list[Checkpoint] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.rounds)

    @property
    def updates(self) -> int:
        return sum(r.updates for r in self.rounds)

    @property
    def train_s(self) -> float:
        return sum(r.round_s for r in self.rounds)

    def _median(self, rates: list[float]) -> float:
        return statistics.median(rates) if rates else float("nan")

    @property
    def collect_fps(self) -> float:
        rounds = [r for r in self.rounds if r.policy] or self.rounds
        return self._median([r.frames / r.collect_s for r in rounds])

    @property
    def updates_per_s(self) -> float:
        return self._median([r.updates / r.update_s for r in self.rounds if r.updates])

    @property
    def overall_fps(self) -> float:
        return self._median([r.frames / r.round_s for r in self.rounds if r.updates])

    @property
    def training_rounds(self) -> int:
        return sum(1 for r in self.rounds if r.updates)

    @property
    def final_reward(self) -> float:
        return self.checkpoints[-1].reward

    def first_reaching(self, target: float) -> Checkpoint | None:
        return next((c for c in self.checkpoints if c.reward >= target), None)


class BudgetedRun:
    """Runs ``loop`` one round at a time, evaluating every ``eval_every`` seconds of training."""

    def __init__(
        self,
        loop: TrainingLoop,
        *,
        seconds: float,
        eval_every: float,
        updates_per_batch: int,
        init_random_frames: int,
        batch_size: int,
    ) -> None:
        self.loop = loop
        self.seconds = seconds
        self.eval_every = eval_every
        self.updates_per_batch = updates_per_batch
        self.init_random_frames = init_random_frames
        self.batch_size = batch_size
        self.result = LoopResult(loop.name)
        self.batches = iter(loop.collector)
        self.next_eval = eval_every
        self.checkpoint()

    @property
    def done(self) -> bool:
        return self.result.train_s >= self.seconds

    def checkpoint(self) -> None:
        result = self.result
        reward = self.loop.evaluate()
        result.checkpoints.append(Checkpoint(result.train_s, result.frames, result.updates, reward))

    def run_round(self) -> None:
        """Collect one batch, store it, anneal the noise and, after the warm-up, train."""
        loop, result = self.loop, self.result
        frames_before = result.frames
        collect, update, whole = Stopwatch(), Stopwatch(), Stopwatch()
        updates = 0
        with whole:
            with collect:
                batch = next(self.batches)
            frames = batch.numel()
            loop.buffer.extend(loop.stored(batch).reshape(-1))
            loop.after_collection(batch)
            if (
                frames_before + frames >= self.init_random_frames
                and len(loop.buffer) >= self.batch_size
            ):
                with update:
                    for _ in range(self.updates_per_batch):
                        loop.update(loop.buffer.sample())
                updates = self.updates_per_batch
                loop.after_updates(loop.buffer)
                loop.collector.update_policy_weights_()
        result.rounds.append(
            Round(
                frames=frames,
                collect_s=collect.seconds,
                updates=updates,
                update_s=update.seconds,
                round_s=whole.seconds,
                policy=frames_before >= self.init_random_frames,
            )
        )
        if result.train_s >= self.next_eval or self.done:
            self.checkpoint()
            while self.next_eval <= result.train_s:
                self.next_eval += self.eval_every
        if self.done:
            loop.collector.shutdown()


def run_interleaved(runs: list[BudgetedRun]) -> None:
    """Advance the run with the least training time by one round until all budgets are spent.

    Interleaving puts both loops under the same outside load at the same time, which
    a shared machine needs for their ratios to mean anything.
    """
    while active := [run for run in runs if not run.done]:
        min(active, key=lambda run: run.result.train_s).run_round()
