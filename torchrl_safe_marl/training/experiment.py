"""One training run of any algorithm: collect → process_batch → store → update → evaluate.

:class:`Experiment` builds the env, the evaluation env, the constraint model and
safety layer (``cfg.safety``), the algorithm (``cfg.algo.name``, see
:mod:`torchrl_safe_marl.algorithms`), the replay buffer of an off-policy algorithm,
the collector and the logger, and runs the rounds. ``train.py``, ``evaluate.py`` and
the benchmarks use it, so that no harness rebuilds a training round of its own: a
benchmark times :meth:`Experiment.collect` and :meth:`Experiment.train_round`, or
drives :meth:`Experiment.run` with :class:`Callback` objects.

A round: the collector returns ``collector.frames_per_batch`` frames; the
algorithm's ``process_batch`` turns them into what it learns from; an off-policy
algorithm stores them and, once ``collector.init_random_frames`` frames are done and
the buffer holds a batch, takes ``train.updates_per_batch`` gradient steps on replay
samples; an on-policy algorithm takes one on the batch itself. Evaluation (the
deterministic policy on ``eval.episodes`` worlds) and checkpoints come every
``eval.interval_frames`` and ``checkpoint.interval_frames`` frames, and once more at
the end.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.collectors import BaseCollector
from torchrl.data import TensorDictReplayBuffer

from torchrl_safe_marl.algorithms import ALGORITHMS, Algorithm
from torchrl_safe_marl.safety.pretrain import FitReport
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.checkpoint import load_checkpoint, save_checkpoint
from torchrl_safe_marl.training.config import validate
from torchrl_safe_marl.training.loggers import build_logger, log_scalars
from torchrl_safe_marl.training.metrics import completed_episodes, evaluate, mean_of, safety_stats
from torchrl_safe_marl.training.progress import PeriodicEvaluation, advance, progress_bar

SPEC_BOUNDS = ("action_low", "action_high")  # state-dict keys that come from the env's spec


class Callback:
    """Hooks into :meth:`Experiment.run`; every method does nothing by default."""

    def on_round_end(
        self, experiment: Experiment, batch: TensorDictBase, stats: dict[str, float]
    ) -> None:
        """After a round's updates, with the collected batch and the round's logged stats."""

    def on_evaluation_end(self, experiment: Experiment, stats: dict[str, float]) -> None:
        """After each periodic (and the final) evaluation, with its metrics."""


class Experiment:
    """The parts of one training run and its loop (see the module docstring).

    Args:
        cfg (DictConfig): the composed config of ``conf/config.yaml``.
        callbacks (Sequence[Callback]): called during :meth:`run`.

    Keyword Args:
        training (bool): ``False`` builds only what evaluating a trained policy needs:
            the evaluation env (which then also serves as :attr:`env`) and the
            algorithm, untrained, with no replay buffer and no constraint-model fit
            (the weights come from a checkpoint, :meth:`load_policy`).
        eval_seed (int, optional): the evaluation env's seed. Defaults to
            ``cfg.seed + 10_000``.

    Attributes:
        env, eval_env: the training env (``cfg.seed``) and the evaluation env
            (``eval_seed``, ``cfg.eval.episodes`` worlds).
        algorithm (Algorithm): networks, loss, optimisers, policies.
        buffer (TensorDictReplayBuffer | None): the replay buffer (off-policy only),
            sized from the env's specs before anything else is built.
        fit (FitReport | None): the learned constraint model's fit, when one was fitted.
        counters (dict): ``frames`` collected and gradient ``updates`` taken.
    """

    def __init__(
        self,
        cfg: DictConfig,
        callbacks: Sequence[Callback] = (),
        *,
        training: bool = True,
        eval_seed: int | None = None,
    ) -> None:
        validate(cfg)
        torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        self.cfg = cfg
        self.callbacks = list(callbacks)
        self.run_dir = Path(cfg.run_dir)
        eval_seed = cfg.seed + 10_000 if eval_seed is None else eval_seed
        self.eval_env = builders.build_env(cfg, seed=eval_seed, num_envs=cfg.eval.episodes)
        self.env = builders.build_env(cfg, seed=cfg.seed) if training else self.eval_env
        algorithm_class = ALGORITHMS[cfg.algo.name]
        self.buffer: TensorDictReplayBuffer | None = None
        if training and not algorithm_class.on_policy:
            # sized before anything else is built: a buffer.size that cannot fit fails here
            keys = algorithm_class.replay_keys(builders.agents_of(self.env))
            self.buffer = builders.build_replay_buffer(cfg, self.env, keys)
        self.fit: FitReport | None = None
        safety = None
        if cfg.safety.enabled:
            model, self.fit = builders.build_constraint_model(
                cfg, self.env, fit=training and not cfg.resume
            )
            if self.fit is not None:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                model.save(self.run_dir / "constraint_model.pt")
            safety = builders.build_safety(cfg, self.env, model)
        self.algorithm: Algorithm = algorithm_class(cfg, self.env, safety)
        self.counters = {"frames": 0, "updates": 0}
        if training and cfg.resume:
            self.load_state_dict(load_checkpoint(cfg.resume))
        self._collector: BaseCollector | None = None
        self._batches: Iterator[TensorDictBase] | None = None

    # ------------------------------------------------------------------ the parts

    @property
    def collector(self) -> BaseCollector:
        """The collector of the frames still to collect, built on first use."""
        if self._collector is None:
            self._collector = builders.build_collector(
                self.cfg,
                self.env,
                self.algorithm.collection_policy,
                self.counters["frames"],
                random_warmup=self.algorithm.random_warmup,
            )
        return self._collector

    def collect(self) -> TensorDictBase:
        """The next collected batch ``[B, T]`` (``StopIteration`` when the run's frames are done)."""
        if self._batches is None:
            self._batches = iter(self.collector)
        return next(self._batches)

    def ready_to_update(self) -> bool:
        """Whether the warm-up is over and the buffer holds a training batch."""
        if self.algorithm.on_policy:
            return True
        return (
            self.counters["frames"] >= self.cfg.collector.init_random_frames
            and len(self.buffer) >= self.cfg.buffer.batch_size
        )

    def train_round(self, batch: TensorDictBase) -> dict[str, float]:
        """Learn from one collected ``batch``; the round's training scalars.

        Off-policy: the processed transitions are stored and, when
        :meth:`ready_to_update`, ``train.updates_per_batch`` gradient steps are taken
        on replay samples; on-policy: one step on the processed batch. The
        collector's policy weights are then refreshed.
        """
        algorithm = self.algorithm
        frames = batch.numel()
        self.counters["frames"] += frames
        data = algorithm.process_batch(batch)
        if self.buffer is not None:
            self.buffer.extend(data)
        algorithm.after_collection(frames)
        stats: dict[str, float] = {}
        if self.ready_to_update():
            steps = 1 if algorithm.on_policy else self.cfg.train.updates_per_batch
            for _ in range(steps):
                stats = algorithm.update(data if self.buffer is None else self.buffer.sample())
                self.counters["updates"] += 1
            algorithm.after_updates(self.buffer)
            if self._collector is not None:
                self._collector.update_policy_weights_()
        return stats

    def evaluate(self) -> dict[str, float]:
        """The deterministic evaluation policy on the evaluation env: mean episode metrics."""
        agents = self.algorithm.agents
        return evaluate(
            self.eval_env,
            self.algorithm.evaluation_policy,
            agents.group,
            self.cfg.env.max_steps,
            agents.teams,
        )

    # ------------------------------------------------------------- state and files

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint holds: the algorithm's state, the counters, the config (YAML)."""
        return {
            **self.algorithm.state_dict(),
            "counters": dict(self.counters),
            "config": OmegaConf.to_yaml(self.cfg, resolve=True),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from a checkpoint's state (networks, optimisers, counters)."""
        self.algorithm.load_state_dict(state)
        self.counters.update(state["counters"])

    def load_policy(self, state: dict[str, Any]) -> None:
        """Only the policy (actor, exploration state, constraint model) of a checkpoint.

        The actor's action bounds (TorchRL ``TanhModule``'s ``*action_low`` and
        ``*action_high`` buffers, one row an agent) are the env spec's, not learned: the
        world's own are kept, so that a policy can be evaluated with more agents.
        """
        policy = self.algorithm.collection_policy
        own = policy.state_dict()
        policy.load_state_dict(
            {
                key: own[key] if key.endswith(SPEC_BOUNDS) and key in own else value
                for key, value in state["policy"].items()
            }
        )
        self.counters.update(state["counters"])

    def checkpoint(self) -> Path:
        """Save :meth:`state_dict` under ``<run_dir>/checkpoints``; its path."""
        return save_checkpoint(
            self.run_dir / "checkpoints", self.counters["frames"], self.state_dict()
        )

    # ----------------------------------------------------------------- the loop

    def run(self) -> dict[str, float]:
        """Train to ``collector.total_frames``, logging, evaluating and checkpointing; the
        final evaluation metrics."""
        cfg, group, teams = self.cfg, self.algorithm.agents.group, self.algorithm.agents.teams
        logger = build_logger(cfg, self.run_dir)
        if self.fit is not None:
            print(
                "constraint model fit (held-out R² per constraint):",
                [round(r, 3) for r in self.fit.heldout_r2],
            )
            for k, (mse, r2) in enumerate(zip(self.fit.heldout_mse, self.fit.heldout_r2)):
                log_scalars(logger, "safety_fit", {f"mse_{k}": mse, f"r2_{k}": r2}, 0)

        def evaluate_and_report() -> dict[str, float]:
            stats = self.evaluate()
            for callback in self.callbacks:
                callback.on_evaluation_end(self, stats)
            return stats

        schedule = PeriodicEvaluation(
            cfg, self.counters["frames"], evaluate_and_report, self.checkpoint, logger
        )
        progress = progress_bar(cfg, self.counters["frames"])
        frames_at_start, start = self.counters["frames"], time.perf_counter()
        try:
            for batch in self.collector:
                train_stats = self.train_round(batch)
                episodes = {
                    **mean_of(completed_episodes(batch, group, teams)),
                    **safety_stats(batch, group),
                }
                stats = {
                    **episodes,
                    **train_stats,
                    **self.algorithm.round_stats(batch),
                    "frames_per_s": (self.counters["frames"] - frames_at_start)
                    / (time.perf_counter() - start),
                    "updates": self.counters["updates"],
                }
                log_scalars(logger, "train", stats, self.counters["frames"])
                for callback in self.callbacks:
                    callback.on_round_end(self, batch, stats)
                advance(
                    progress, batch.numel(), episodes, schedule.after_round(self.counters["frames"])
                )
        finally:
            progress.close()
            self.close()
        return schedule.finish(self.counters["frames"])

    def close(self) -> None:
        """Shut the collector (and its worker processes) down."""
        if self._collector is not None:
            self._collector.shutdown()
            self._collector = None
            self._batches = None
