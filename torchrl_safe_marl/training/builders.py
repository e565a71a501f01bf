"""Build the parts of a training run from its Hydra config.

Each function turns one config group into TorchRL objects that every algorithm
shares: the env (``cfg.env``), the constraint model and safety layer
(``cfg.safety``), the collector (``cfg.collector``) and the replay buffer
(``cfg.buffer``). The networks, losses and optimisers are the algorithm's
(:mod:`torchrl_safe_marl.algorithms`).
"""

from __future__ import annotations

from functools import partial

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import BaseCollector, Collector, MultiSyncCollector
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, TransformedEnv

from torchrl_safe_marl.envs import make_env
from torchrl_safe_marl.envs.episode_sum import EpisodeSum
from torchrl_safe_marl.envs.groups import actuator_of, agents_of, base_env, groups_of
from torchrl_safe_marl.envs.scripted import TargetSeekingUAVController
from torchrl_safe_marl.errors import ConfigError, config_section
from torchrl_safe_marl.safety import (
    SAFETY_MODELS,
    AnalyticConstraintModel,
    LearnedConstraintModel,
    SafetyLayer,
)
from torchrl_safe_marl.safety.pretrain import FitReport, fit_constraint_model
from torchrl_safe_marl.schema import PRETRAIN_BEHAVIOURS
from torchrl_safe_marl.training.replay import build_storage, frame_bytes

# Per-episode sums kept by EpisodeSum for logging, under the group: (source, total).
EPISODE_SUMS = {
    "reward": "episode_reward",
    "cost": "episode_cost",
    ("info", "collisions"): "episode_collisions",
    ("info", "distance"): "episode_distance",
}


def build_env(
    cfg: DictConfig, seed: int, num_envs: int | None = None, constraints: bool | None = None
) -> TransformedEnv:
    """The env of ``cfg.env`` with the transforms the run needs.

    ``InitTracker`` marks episode starts (OU noise and parameter noise reset on it);
    ``EpisodeSum`` accumulates each agent's reward, cost, collisions and distance over the
    episode, and ``StepCounter`` its length, for logging. The constraints are computed
    only for a run with a safety layer (or where ``constraints`` asks for them): nothing
    else reads them.
    """
    overrides = {"seed": seed, "device": cfg.device}
    if num_envs is not None:
        overrides["num_envs"] = num_envs
    if constraints is None:
        constraints = cfg.env.get("constraints", bool(cfg.safety.enabled))
    overrides["constraints"] = bool(constraints)
    with config_section("env"):
        env = make_env(OmegaConf.to_container(cfg.env, resolve=True), **overrides)
    groups = list(base_env(env).group_map)
    sources = [
        (group, *((key,) if isinstance(key, str) else key))
        for group in groups
        for key in EPISODE_SUMS
    ]
    totals = [(group, total) for group in groups for total in EPISODE_SUMS.values()]
    return TransformedEnv(
        env,
        Compose(
            InitTracker(),
            StepCounter(),
            EpisodeSum(in_keys=sources, out_keys=totals, reset_keys=["_reset"] * len(sources)),
        ),
    )


def build_constraint_model(
    cfg: DictConfig, env: EnvBase, fit: bool, group: str | None = None
) -> tuple[TensorDictModuleBase, FitReport | None]:
    """The constraint model of ``cfg.safety.model`` for ``group`` (the env's only one by
    default).

    ``analytic`` reads the env's ``constraint_jacobian``. ``learned`` is Dalal et al.'s
    g(o; w_k): loaded from ``cfg.safety.pretrain.load`` if given, otherwise, when
    ``fit`` is set, fitted on random-action episodes of ``env`` (step 1 of Safe-MADDPG),
    else built untrained (its weights then come from a checkpoint).
    """
    agents = agents_of(env) if group is None else groups_of(env)[group]
    if cfg.safety.model not in SAFETY_MODELS:
        raise ConfigError(
            f"safety.model={cfg.safety.model!r} is unknown; known: {list(SAFETY_MODELS)}"
        )
    if cfg.safety.model == "analytic":
        keys = env.observation_spec.keys(True)
        actuator = actuator_of(env)
        if actuator is not None and (agents.group, "constraint_force_jacobian") in keys:
            return AnalyticConstraintModel(group=agents.group, actuator=actuator), None
        if (agents.group, "constraint_jacobian") not in keys:
            raise ConfigError(
                f"safety.model=analytic needs the env's constraint_jacobian; scenario "
                f"{cfg.env.scenario!r} has none (its actions act nonlinearly): use safety.model=learned"
            )
        return AnalyticConstraintModel(group=agents.group), None
    pretrain = cfg.safety.pretrain
    if pretrain.load:
        return LearnedConstraintModel.load(pretrain.load), None
    options = {  # runs configured before these options keep Dalal's g(o)
        "action_input": pretrain.get("action_input", False),
        "partner_observation": pretrain.get("partner_observation", False),
    }
    if not fit:
        n_constraints = env.observation_spec[agents.group, "constraint"].shape[-1]
        coupled = (agents.group, "constraint_partner") in env.observation_spec.keys(True)
        model = LearnedConstraintModel(
            agents.observation_dim,
            agents.action_dim,
            n_constraints,
            hidden=pretrain.hidden,
            coupled=coupled,
            group=agents.group,
            **options,
        )
        return model, None
    behaviour = pretrain.get("behaviour", "random")
    if behaviour not in PRETRAIN_BEHAVIOURS:
        raise ConfigError(
            f"safety.pretrain.behaviour={behaviour!r} is unknown; "
            f"known: {list(PRETRAIN_BEHAVIOURS)}"
        )
    if behaviour == "scripted":
        if cfg.env.scenario != "uav":
            raise ConfigError(
                "safety.pretrain.behaviour=scripted has a scripted controller for env=uav only, "
                f"not {cfg.env.scenario!r}"
            )
        options |= {
            "policy": TargetSeekingUAVController(group=agents.group),
            "random_fraction": pretrain.random_fraction,
            "action_noise": pretrain.action_noise,
        }
    with config_section("safety"):
        return fit_constraint_model(
            base_env(env),
            num_episodes=pretrain.episodes,
            hidden=pretrain.hidden,
            epochs=pretrain.epochs,
            batch_size=pretrain.batch_size,
            lr=pretrain.lr,
            seed=cfg.seed,
            group=agents.group,
            near_weight=pretrain.get("near_weight", 1.0),
            hold=pretrain.get("hold", 1),  # runs configured before the key: one step
            actuator=actuator_of(env),
            **options,
        )


def build_safety(
    cfg: DictConfig,
    env: EnvBase,
    model: TensorDictModuleBase | None = None,
    group: str | None = None,
) -> SafetyLayer | None:
    """The safety layer of ``cfg.safety`` for ``group`` (the env's only one by default;
    ``None`` when it is off)."""
    if not cfg.safety.enabled:
        return None
    agents = agents_of(env) if group is None else groups_of(env)[group]
    if model is None:
        model, _ = build_constraint_model(cfg, env, fit=False, group=agents.group)
    with config_section("safety"):
        return SafetyLayer(
            model,
            group=agents.group,
            solver=cfg.safety.solver,
            soft=cfg.safety.soft,
            rho=cfg.safety.rho,
            thresholds=cfg.safety.thresholds,
            margin=cfg.safety.margin,
            iterations=cfg.safety.get("iterations", 1),
            action_spec=env.full_action_spec[agents.group, "action"],
        )


def build_group_layers(cfg: DictConfig, env: EnvBase) -> TensorDictSequential:
    """One safety layer per group that has constraints, with the analytic model, for an
    env of several groups (each group's actions are corrected against its own
    constraints: team mates and obstacles)."""
    if cfg.safety.model != "analytic":
        raise ConfigError(
            f"safety.model={cfg.safety.model} with several groups of agents "
            f"{list(base_env(env).group_map)}: only safety.model=analytic is built per group"
        )
    layers = [
        build_safety(cfg, env, group=group)
        for group in base_env(env).group_map
        if env.observation_spec[group, "constraint"].shape[-1] > 0
    ]
    return TensorDictSequential(*layers)


def build_collector(
    cfg: DictConfig,
    env: EnvBase,
    policy: TensorDictModuleBase,
    frames_done: int,
    random_warmup: bool = True,
) -> BaseCollector:
    """TorchRL collector of ``cfg.collector`` for the frames still to collect.

    ``sync``: a :class:`~torchrl.collectors.Collector` over ``env`` in this process.
    ``multi_sync``: a :class:`~torchrl.collectors.MultiSyncCollector` over
    ``cfg.collector.num_workers`` processes, each with its own batched env built from
    the config (``env`` itself is not stepped) and seeded from
    :func:`worker_seeds`; a batch is the ``frames_per_batch / num_workers`` frames
    of every worker concatenated along the worlds, ``[num_workers · num_envs, T]``,
    and each worker takes its share of the random warm-up frames.

    The first ``cfg.collector.init_random_frames`` frames take uniformly random
    actions when ``random_warmup`` allows it (they bypass the policy, and so a safety
    layer in it: the algorithm says, :attr:`Algorithm.random_warmup
    <torchrl_safe_marl.algorithms.Algorithm.random_warmup>`); otherwise the policy
    collects them (training still waits for them).
    """
    init_random = max(cfg.collector.init_random_frames - frames_done, 0) if random_warmup else 0
    common = {
        "frames_per_batch": cfg.collector.frames_per_batch,
        "total_frames": cfg.collector.total_frames - frames_done,
        "auto_register_policy_transforms": False,
    }
    if cfg.collector.kind == "sync":
        return Collector(env, policy, init_random_frames=init_random or None, **common)
    workers = cfg.collector.num_workers
    env_cfg = OmegaConf.create(
        {"env": OmegaConf.to_container(cfg.env, resolve=True), "device": cfg.device}
    )
    return MultiSyncCollector(
        [
            partial(build_env, env_cfg, seed=seed, constraints=bool(cfg.safety.enabled))
            for seed in worker_seeds(cfg.seed, workers)
        ],
        policy,
        init_random_frames=-(-init_random // workers) or None,
        cat_results=0,
        num_threads=cfg.torch_threads,
        num_sub_threads=cfg.torch_threads,
        **common,
    )


def worker_seeds(seed: int, num_workers: int) -> list[int]:
    """Distinct env seeds of the collector workers of a run, spawned from its ``seed``."""
    return [
        int(child.generate_state(1)[0]) for child in np.random.SeedSequence(seed).spawn(num_workers)
    ]


def build_replay_buffer(
    cfg: DictConfig, env: EnvBase | None = None, keys: list | None = None
) -> TensorDictReplayBuffer:
    """Uniform replay over the last ``cfg.buffer.size`` frames, kept as ``cfg.buffer.storage`` says.

    ``memory``: tensors on ``cfg.device``; ``memmap``: memory-mapped files in
    ``cfg.buffer.scratch_dir``, sampled to ``cfg.device``. With ``env`` and the stored
    ``keys`` (the algorithm's ``replay_keys``), a frame is sized from the env's specs
    first and a ``buffer.size`` that
    does not fit in the available memory (or the scratch dir's free disk) raises a
    :class:`ConfigError` naming the largest one that does
    (:func:`~torchrl_safe_marl.training.replay.check_storage_size`); the storage
    itself is allocated at the first ``extend``, where
    :func:`~torchrl_safe_marl.training.replay.reporting_failed_allocation` turns a
    failed allocation into one too.
    """
    storage = cfg.buffer.get("storage", "memory")
    bytes_per_frame = None if env is None or keys is None else frame_bytes(env, keys)
    transform = None
    if storage == "memmap" and torch.device(cfg.device).type != "cpu":

        def transform(sample: TensorDictBase) -> TensorDictBase:
            return sample.to(cfg.device)  # the files stay on the CPU

    return TensorDictReplayBuffer(
        storage=build_storage(
            cfg.buffer.size,
            storage,
            device=cfg.device,
            scratch_dir=cfg.buffer.get("scratch_dir") if storage == "memmap" else None,
            bytes_per_frame=bytes_per_frame,
        ),
        sampler=RandomSampler(),
        batch_size=cfg.buffer.batch_size,
        transform=transform,
    )
