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

A checkpoint (:mod:`~torchrl_safe_marl.training.checkpoint`, data only) holds what
resuming needs to go on exactly as the run would have: besides the networks, optimisers
and exploration state, the random-number states (torch, numpy, Python), the envs'
generators and episodes in progress, the collector's current step, the evaluation
schedule and, with ``checkpoint.buffer=true``, the replay buffer. ``resume=PATH``
continues from a checkpoint, ``resume=auto`` from the run directory's newest one (or
starts afresh when there is none). SIGINT and SIGTERM (and, under submitit, its
preemption signal) end the round, write a checkpoint and raise :class:`Interrupted`.
A run whose sizes do not fit in memory fails in one line naming them
(:class:`~torchrl_safe_marl.errors.ConfigError`), as does a run directory
that cannot be written.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import BaseCollector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger

from torchrl_safe_marl.algorithms import ALGORITHMS, Algorithm
from torchrl_safe_marl.envs.groups import base_env, groups_of
from torchrl_safe_marl.safety.pretrain import FitReport
from torchrl_safe_marl.training import builders, replay
from torchrl_safe_marl.training.checkpoint import (
    CheckpointError,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
    to_data,
    to_numpy,
)
from torchrl_safe_marl.training.config import validate
from torchrl_safe_marl.training.interruption import Interrupted, StopSignals, signals_ignored
from torchrl_safe_marl.training.loggers import build_logger, log_scalars
from torchrl_safe_marl.training.metrics import completed_episodes, evaluate, mean_of, safety_stats
from torchrl_safe_marl.training.progress import PeriodicEvaluation, ProgressBar
from torchrl_safe_marl.training.run_files import (
    allocation_errors,
    clear_stale_memmap,
    resume_path,
    writable_run_dir,
)

SPEC_BOUNDS = ("action_low", "action_high")  # state-dict keys that come from the env's spec


def episodes_state(env: EnvBase) -> dict[str, Any] | None:
    """The episodes in progress of ``env``'s particle world, or ``None`` for an env that
    cannot save them (PyFlyt's PyBullet worlds: a run resumed on it starts new episodes)."""
    simulator = getattr(base_env(env), "simulator", None)
    return None if simulator is None else simulator.get_state()


def _sizes(node: DictConfig, prefix: str, *keys: str) -> str:
    """``prefix.key=value`` for those of ``keys`` that ``node`` sets."""
    return ", ".join(f"{prefix}.{key}={node[key]}" for key in keys if key in node)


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
        counters (dict): ``frames`` collected, gradient ``updates`` taken and the summed
            ``cost`` of every collected frame (the cost paid while learning).
        resumed_from (Path | None): the checkpoint the run continues from (``cfg.resume``;
            for ``resume=auto``, the run directory's newest, or ``None`` when it has none).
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
        self.run_dir = writable_run_dir(Path(cfg.run_dir)) if training else Path(cfg.run_dir)
        resume = resume_path(cfg) if training else None
        env = cfg.env
        sizes = _sizes(
            env, "env", "n_agents", "n_pursuers", "n_evaders", "n_obstacles", "max_steps"
        )
        eval_seed = cfg.seed + 10_000 if eval_seed is None else eval_seed
        building_eval = f"building the evaluation env (eval.episodes={cfg.eval.episodes}, {sizes})"
        with allocation_errors(building_eval):
            self.eval_env = builders.build_env(cfg, seed=eval_seed, num_envs=cfg.eval.episodes)
        with allocation_errors(f"building the env (env.num_envs={env.num_envs}, {sizes})"):
            self.env = builders.build_env(cfg, seed=cfg.seed) if training else self.eval_env
        algorithm_class = ALGORITHMS[cfg.algo.name]
        self.buffer: TensorDictReplayBuffer | None = None
        if resume is not None and cfg.buffer.get("storage") == "memmap":
            clear_stale_memmap(Path(cfg.buffer.scratch_dir))
        if training and not algorithm_class.on_policy:
            # sized before anything else is built: a buffer.size that cannot fit fails here
            keys = algorithm_class.replay_keys(groups_of(self.env))
            self.buffer = builders.build_replay_buffer(cfg, self.env, keys)
        self.fit: FitReport | None = None
        safety = None
        if cfg.safety.enabled and len(groups_of(self.env)) > 1:
            safety = builders.build_group_layers(cfg, self.env)
        elif cfg.safety.enabled:
            with allocation_errors("building the constraint model (safety.pretrain.*)"):
                model, self.fit = builders.build_constraint_model(
                    cfg, self.env, fit=training and resume is None
                )
            if self.fit is not None:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                model.save(self.run_dir / "constraint_model.pt")
            safety = builders.build_safety(cfg, self.env, model)
        networks = (
            _sizes(cfg.algo, "algo", "num_cells") + ", " + _sizes(cfg.critic, "critic", "num_cells")
        )
        with allocation_errors(f"building the networks ({networks})"):
            self.algorithm: Algorithm = algorithm_class(cfg, self.env, safety)
        # cost: every collected frame's cost, summed (the cost paid while learning)
        self.counters = {"frames": 0, "updates": 0, "cost": 0.0}
        self._collector: BaseCollector | None = None
        self._batches: Iterator[TensorDictBase] | None = None
        self._schedule: PeriodicEvaluation | None = None
        self._resumed_schedule: dict[str, int] | None = None
        self._resumed_run: dict[str, Any] | None = None  # applied once the collector exists
        self.resumed_from = resume
        if resume is not None:
            self.load_state_dict(load_checkpoint(resume), path=resume)

    # ------------------------------------------------------------------ the parts

    @property
    def collector(self) -> BaseCollector:
        """The collector of the frames still to collect, built on first use (and then
        brought to the resumed checkpoint's step, when resuming)."""
        if self._collector is None:
            # worker processes ignore SIGINT and SIGTERM: this process ends the round
            with signals_ignored(self.cfg.collector.kind != "sync"):
                self._collector = builders.build_collector(
                    self.cfg,
                    self.env,
                    self.algorithm.collection_policy,
                    self.counters["frames"],
                    random_warmup=self.algorithm.random_warmup,
                )
            if self._resumed_run is not None:
                self._restore_run(self._resumed_run)
                self._resumed_run = None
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
        self.counters["frames"] += batch.numel()
        cost = batch.get(("next", "cost"), None)
        if cost is not None:
            self.counters["cost"] += cost.sum().item()
        data = algorithm.process_batch(batch)
        if self.buffer is not None:
            # the first extend allocates the storage: a failure there is one line
            with replay.reporting_failed_allocation(self.buffer.storage, data):
                self.buffer.extend(data)
        algorithm.after_collection(batch)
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
        return evaluate(
            self.eval_env,
            self.algorithm.evaluation_policy,
            self.algorithm.teams,
            self.cfg.env.max_steps,
        )

    # ------------------------------------------------------------- state and files

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint holds, as data only.

        The algorithm's state (networks, optimisers, exploration state), the counters,
        the config (YAML) and, under ``"run"``, what an exact resume needs besides: the
        random-number states, the envs' generators and episodes in progress
        (:meth:`~torchrl_safe_marl.envs.simulator.ParticleSimulator.get_state`) and the
        collector's current step (the observations it acts on next, the noise state it
        carries), where the env can save its episodes (:func:`episodes_state`), and the
        evaluation schedule; with ``checkpoint.buffer=true``, the
        replay buffer under ``"buffer"`` (TorchRL's ``state_dict``: its storage and
        write cursor).
        """
        envs: dict[str, Any] = {}
        eval_state = episodes_state(self.eval_env)
        if eval_state is not None:
            envs["eval"] = eval_state
        run: dict[str, Any] = {"rng": rng_state()}
        train_state = episodes_state(self.env) if self._collector is not None else None
        if train_state is not None and self.cfg.collector.kind == "sync":
            envs["train"] = train_state
            # The collector's current step lives in its private carrier: TorchRL's collector
            # state_dict leaves the carrier out (load_state_dict starts a fresh trajectory) and
            # no public attribute gives it (the review of pytorch/rl#4230 notes it is not saved)
            carrier = getattr(self._collector, "_carrier", None)
            if carrier is not None:
                run["carrier"] = carrier.to_dict()
        run["envs"] = to_data(envs)
        if self._schedule is not None:
            run["schedule"] = self._schedule.state_dict()
        state = {
            **self.algorithm.state_dict(),
            "counters": dict(self.counters),
            "config": OmegaConf.to_yaml(self.cfg, resolve=True),
            "run": run,
        }
        if self.buffer is not None and self.cfg.checkpoint.get("buffer", False):
            state["buffer"] = self.buffer.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any], path: Path | str | None = None) -> None:
        """Continue from a checkpoint's state (networks, optimisers, counters, and what an
        exact resume needs: see :meth:`state_dict`).

        The random-number states, the envs' episodes and the collector's step are
        restored once the collector is built (building it resets the envs).

        Raises:
            CheckpointError: naming ``path``, when the checkpoint's networks or buffer do
                not fit this run's config.
        """
        where = f"{path}" if path is not None else "the checkpoint"
        try:
            self.algorithm.load_state_dict(state)
            if "buffer" in state and self.buffer is not None:
                self._load_buffer(state["buffer"])
        except (RuntimeError, KeyError, ValueError) as error:
            lines = [line.strip() for line in str(error).splitlines() if line.strip()]
            cause = next(
                (line for line in lines if "size mismatch" in line), lines[0] if lines else ""
            )
            raise CheckpointError(
                f"{where} does not fit this run's config ({self.cfg.algo.name}, "
                f"{self.cfg.env.scenario}): {cause[:300] or type(error).__name__}"
            ) from error
        self.counters.update(state["counters"])
        run = state.get("run")
        if run is not None:
            self._resumed_schedule = run.get("schedule")
            self._resumed_run = run
            if self._collector is not None:
                self._restore_run(run)
                self._resumed_run = None

    def _load_buffer(self, saved: dict[str, Any]) -> None:
        """The replay buffer of a checkpoint, in a storage allocated where ``buffer.storage``
        says (on ``device``, or in ``buffer.scratch_dir``'s files) before it is filled."""
        storage = self.buffer.storage
        content = saved.get("_storage", {}).get("_storage")
        if not storage.initialized and isinstance(content, dict) and content:
            frames = TensorDict().load_state_dict(content, strict=False)
            # a first write allocates the storage where buffer.storage says (a failure: one
            # line); load_state_dict alone would allocate a plain TensorDict of the saved
            # tensors instead. The frame written is overwritten by the load.
            with replay.reporting_failed_allocation(storage, frames[0]):
                storage.set(0, frames[0], set_cursor=False)
        self.buffer.load_state_dict(saved)

    def _restore_run(self, run: dict[str, Any]) -> None:
        """The random-number states, envs and collector step of a checkpoint's ``"run"``."""
        envs = to_numpy(run.get("envs", {}))
        if "eval" in envs:
            base_env(self.eval_env).simulator.set_state(envs["eval"])
        if "train" in envs and self.cfg.collector.kind == "sync":
            base_env(self.env).simulator.set_state(envs["train"])
            # private: TorchRL's collector state_dict leaves the carrier (the step a resumed
            # run continues from) out and has no public accessor for it (see state_dict)
            carrier = getattr(self._collector, "_carrier", None)
            if carrier is not None and "carrier" in run:
                saved = TensorDict(
                    run["carrier"], batch_size=carrier.batch_size, device=carrier.device
                )
                carrier.update(saved)
        set_rng_state(run["rng"])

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
        """Save :meth:`state_dict` under ``<run_dir>/checkpoints``; its path.

        Raises:
            CheckpointError: one line naming the file and the cause, when it cannot be
                written (the previous checkpoint stays intact).
        """
        with allocation_errors("writing a checkpoint (checkpoint.buffer, buffer.size)"):
            state = self.state_dict()
        return save_checkpoint(self.run_dir / "checkpoints", self.counters["frames"], state)

    # ----------------------------------------------------------------- the loop

    def _report_fit(self, logger: Logger | None) -> None:
        """The constraint model's held-out fit, printed and logged, when one was fitted."""
        if self.fit is not None:
            print(
                "constraint model fit (held-out R² per constraint):",
                [round(r, 3) for r in self.fit.heldout_r2],
            )
            for k, (mse, r2) in enumerate(zip(self.fit.heldout_mse, self.fit.heldout_r2)):
                log_scalars(logger, "safety_fit", {f"mse_{k}": mse, f"r2_{k}": r2}, 0)

    def _evaluate_and_report(self) -> dict[str, float]:
        """An evaluation (an allocation failure: one line), told to the callbacks."""
        cfg = self.cfg
        with allocation_errors(
            f"evaluating (eval.episodes={cfg.eval.episodes}, env.max_steps={cfg.env.max_steps})"
        ):
            stats = self.evaluate()
        for callback in self.callbacks:
            callback.on_evaluation_end(self, stats)
        return stats

    def run(self) -> dict[str, float]:
        """Train to ``collector.total_frames``, logging, evaluating and checkpointing; the
        final evaluation metrics.

        Raises:
            Interrupted: after SIGINT or SIGTERM (or submitit's preemption signal, whose
                own handler then requeues the job), once the round is done and a
                checkpoint is written.
            ConfigError: one line, when an allocation fails (naming the sizes).
            CheckpointError: one line, when a checkpoint cannot be written.
        """
        cfg, groups = self.cfg, self.algorithm.teams
        logger = build_logger(cfg, self.run_dir)
        self._report_fit(logger)
        schedule = self._schedule = PeriodicEvaluation(
            cfg,
            self.counters["frames"],
            self._evaluate_and_report,
            self.checkpoint,
            logger,
            state=self._resumed_schedule,
        )
        progress = ProgressBar(cfg, self.counters["frames"])
        training = (
            f"training (collector.frames_per_batch={cfg.collector.frames_per_batch}, "
            + (f"buffer.batch_size={cfg.buffer.batch_size}, " if self.buffer is not None else "")
            + f"env.num_envs={cfg.env.num_envs})"
        )
        stop = StopSignals()
        # this process's frames and time only: a resumed run's rate is its own
        frames_at_start, start = self.counters["frames"], time.perf_counter()
        try:
            with allocation_errors(training):
                collector = self.collector
                stop.install()
                for batch in collector:
                    train_stats = self.train_round(batch)
                    episodes = {
                        **mean_of(completed_episodes(batch, groups)),
                        **safety_stats(batch, groups),
                    }
                    stats = {
                        **episodes,
                        **train_stats,
                        **self.algorithm.round_stats(batch),
                        "frames_per_s": (self.counters["frames"] - frames_at_start)
                        / (time.perf_counter() - start),
                        "updates": self.counters["updates"],
                        "cumulative_cost": self.counters["cost"],
                    }
                    log_scalars(logger, "train", stats, self.counters["frames"])
                    for callback in self.callbacks:
                        callback.on_round_end(self, batch, stats)
                    evaluation = schedule.after_round(self.counters["frames"])
                    progress.advance(batch.numel(), episodes, evaluation)
                    frames = self.counters["frames"]
                    if stop.received is not None and frames < cfg.collector.total_frames:
                        path = schedule.checkpoint_at(frames)
                        progress.close()
                        stop.chain()  # submitit's handler requeues the job and exits
                        raise Interrupted(stop.name, frames, path)
            stop.restore()
            return schedule.finish(self.counters["frames"])
        finally:
            stop.restore()
            progress.close()
            self.close()

    def close(self) -> None:
        """Shut the collector (and its worker processes) down."""
        if self._collector is not None:
            self._collector.shutdown()
            self._collector = None
            self._batches = None
