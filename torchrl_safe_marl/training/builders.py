"""Build the parts of a training run from its Hydra config.

Each function turns one config group into TorchRL objects: the env
(``cfg.env``), the policy (actor + ``cfg.exploration`` + ``cfg.safety``), the critic
(``cfg.critic``), the loss and its target updater (``cfg.algo``), the optimisers,
the collector (``cfg.collector``) and the replay buffer; for ``algo=reinforce`` the
stochastic actor, the state-value baseline and the REINFORCE loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import (
    AddStateIndependentNormalScale,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torchrl.collectors import BaseCollector, Collector, MultiSyncCollector
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, TransformedEnv
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TruncatedNormal, ValueOperator
from torchrl.objectives import ReinforceLoss, SoftUpdate, ValueEstimators

from torchrl_safe_marl.envs import ParticleEnv, make_env
from torchrl_safe_marl.envs.episode_sum import EpisodeSum
from torchrl_safe_marl.envs.scripted import TargetSeekingUAVController
from torchrl_safe_marl.modules import (
    action_bounds_from_spec,
    make_actor,
    make_critic,
    make_exploration,
)
from torchrl_safe_marl.objectives import FusedSoftUpdate, MADDPGLoss
from torchrl_safe_marl.safety import AnalyticConstraintModel, LearnedConstraintModel, SafetyLayer
from torchrl_safe_marl.safety.pretrain import FitReport, fit_constraint_model
from torchrl_safe_marl.training.config import CRITIC_ACTIONS, ConfigError, config_section
from torchrl_safe_marl.training.replay import build_storage, frame_bytes

# Per-episode sums kept by EpisodeSum for logging, under the group: (source, total).
EPISODE_SUMS = {
    "reward": "episode_reward",
    ("info", "collisions"): "episode_collisions",
    ("info", "distance"): "episode_distance",
}


@dataclass
class Agents:
    """What the networks and the metrics need to know of the env's group of agents."""

    group: str
    n_agents: int
    observation_dim: int
    action_dim: int
    has_position: bool
    teams: dict[str, slice]  # the scenario's teams in the group where it holds several, else {}


def base_env(env: EnvBase) -> ParticleEnv:
    """The :class:`ParticleEnv` under a stack of transforms."""
    return env.base_env if isinstance(env, TransformedEnv) else env


def build_env(
    cfg: DictConfig, seed: int, num_envs: int | None = None, constraints: bool | None = None
) -> TransformedEnv:
    """The env of ``cfg.env`` with the transforms the run needs.

    ``InitTracker`` marks episode starts (OU noise and parameter noise reset on it);
    ``EpisodeSum`` accumulates each agent's reward, collisions and distance over the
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
    group = agents_of(env).group
    sources = [(group, *((key,) if isinstance(key, str) else key)) for key in EPISODE_SUMS]
    totals = [(group, total) for total in EPISODE_SUMS.values()]
    return TransformedEnv(
        env,
        Compose(
            InitTracker(),
            StepCounter(),
            EpisodeSum(in_keys=sources, out_keys=totals, reset_keys=["_reset"] * len(sources)),
        ),
    )


def agents_of(env: EnvBase) -> Agents:
    """The single agent group of ``env`` and its sizes."""
    groups = list(base_env(env).group_map)
    if len(groups) != 1:
        raise ValueError(
            f"training needs one group of agents, the env has {groups}; set env.group_map=all_in_one"
        )
    group = groups[0]
    observation = env.observation_spec[group, "observation"]
    action = env.full_action_spec[group, "action"]
    teams = base_env(env).teams_of(group)
    return Agents(
        group=group,
        n_agents=observation.shape[-2],
        observation_dim=observation.shape[-1],
        action_dim=action.shape[-1],
        has_position=(group, "position") in env.observation_spec.keys(True),
        teams=teams if len(teams) > 1 else {},
    )


def build_actor(cfg: DictConfig, env: EnvBase) -> TensorDictModuleBase:
    """Deterministic actors μ_i(o_i) (layer-norm ones for parameter noise)."""
    agents = agents_of(env)
    with config_section("algo"):
        return make_actor(
            agents.observation_dim,
            agents.action_dim,
            agents.n_agents,
            group=agents.group,
            share_params=cfg.algo.share_params,
            num_cells=list(cfg.algo.num_cells),
            layer_norm=cfg.exploration.kind == "param_noise",
            action_spec=env.full_action_spec[agents.group, "action"],
            write_preactivation=cfg.algo.policy_reg_coef > 0,
            device=cfg.device,
        )


def build_exploration(cfg: DictConfig, env: EnvBase, actor: TensorDictModuleBase):
    """The exploration module of ``cfg.exploration``, placed after the actor."""
    agents = agents_of(env)
    params = {key: value for key, value in cfg.exploration.items() if key != "kind"}
    with config_section("exploration"):
        return make_exploration(
            cfg.exploration.kind,
            actor,
            env.full_action_spec[agents.group, "action"],
            action_key=(agents.group, "action"),
            **params,
        )


SAFETY_MODELS = ("analytic", "learned")
PRETRAIN_BEHAVIOURS = ("random", "scripted")  # the actions of Dalal's step 1


def build_constraint_model(
    cfg: DictConfig, env: EnvBase, fit: bool
) -> tuple[TensorDictModuleBase, FitReport | None]:
    """The constraint model of ``cfg.safety.model``.

    ``analytic`` reads the env's ``constraint_jacobian``. ``learned`` is Dalal et al.'s
    g(o; w_k): loaded from ``cfg.safety.pretrain.load`` if given, otherwise, when
    ``fit`` is set, fitted on random-action episodes of ``env`` (step 1 of Safe-MADDPG),
    else built untrained (its weights then come from a checkpoint).
    """
    agents = agents_of(env)
    if cfg.safety.model not in SAFETY_MODELS:
        raise ConfigError(
            f"safety.model={cfg.safety.model!r} is unknown; known: {list(SAFETY_MODELS)}"
        )
    if cfg.safety.model == "analytic":
        keys = env.observation_spec.keys(True)
        actuator = base_env(env).scenario.actuator()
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
            actuator=base_env(env).scenario.actuator(),
            **options,
        )


def build_safety(
    cfg: DictConfig, env: EnvBase, model: TensorDictModuleBase | None = None
) -> SafetyLayer | None:
    """The safety layer of ``cfg.safety`` (``None`` when it is off)."""
    if not cfg.safety.enabled:
        return None
    agents = agents_of(env)
    if model is None:
        model, _ = build_constraint_model(cfg, env, fit=False)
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


def build_policy(
    actor: TensorDictModuleBase,
    exploration: TensorDictModuleBase,
    safety: SafetyLayer | None = None,
) -> TensorDictSequential:
    """The collection policy: actor, exploration noise, then the safety layer if any."""
    return TensorDictSequential(actor, exploration, *([safety] if safety is not None else []))


def build_eval_policy(
    actor: TensorDictModuleBase, safety: SafetyLayer | None
) -> TensorDictModuleBase:
    """The deterministic policy of evaluation: the actor, made safe by the layer if any."""
    return actor if safety is None else TensorDictSequential(actor, safety)


def build_critic(cfg: DictConfig, env: EnvBase) -> TensorDictModuleBase:
    """The critic of ``cfg.critic`` (centralized, independent or k-nearest-neighbour)."""
    agents = agents_of(env)
    params = {key: value for key, value in cfg.critic.items() if key != "kind"}
    params["num_cells"] = list(params["num_cells"])
    with config_section("critic"):
        return make_critic(
            cfg.critic.kind,
            agents.observation_dim,
            agents.action_dim,
            agents.n_agents,
            group=agents.group,
            device=cfg.device,
            **params,
        )


def build_loss(
    cfg: DictConfig, env: EnvBase, actor: TensorDictModuleBase, critic: TensorDictModuleBase
) -> tuple[MADDPGLoss, SoftUpdate]:
    """The MADDPG loss with a TD(0) value estimator, and its soft target updater."""
    loss = MADDPGLoss(
        actor,
        critic,
        group=agents_of(env).group,
        others_actions=cfg.algo.others_actions,
        policy_reg_coef=cfg.algo.policy_reg_coef,
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.algo.gamma)
    return loss, FusedSoftUpdate(loss, tau=cfg.algo.tau)


def build_optimizers(cfg: DictConfig, loss: MADDPGLoss) -> dict[str, torch.optim.Optimizer]:
    """One Adam optimiser for the actors and one for the critics.

    ``fused=True``: one kernel updates all of a network's parameters, where the
    default loops over them (a tenth of a gradient step for these small networks).
    """
    return {
        "actor": torch.optim.Adam(
            loss.actor_network_params.values(True, True), lr=cfg.algo.lr_actor, fused=True
        ),
        "critic": torch.optim.Adam(
            loss.value_network_params.values(True, True), lr=cfg.algo.lr_critic, fused=True
        ),
    }


def build_collector(
    cfg: DictConfig, env: EnvBase, policy: TensorDictModuleBase, frames_done: int
) -> BaseCollector:
    """TorchRL collector of ``cfg.collector`` for the frames still to collect.

    ``sync``: a :class:`~torchrl.collectors.Collector` over ``env`` in this process.
    ``multi_sync``: a :class:`~torchrl.collectors.MultiSyncCollector` over
    ``cfg.collector.num_workers`` processes, each with its own batched env built from
    the config (``env`` itself is not stepped) and seeded from
    :func:`worker_seeds`; a batch is the ``frames_per_batch / num_workers`` frames
    of every worker concatenated along the worlds, ``[num_workers · num_envs, T]``,
    and each worker takes its share of the random warm-up frames.

    The collector's uniformly random warm-up actions bypass the policy, and so the
    safety layer in it: with the layer on, the warm-up frames are collected by the
    noisy policy through the layer instead (training still waits for them).
    """
    init_random = max(cfg.collector.init_random_frames - frames_done, 0)
    if cfg.safety.enabled:
        init_random = 0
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


def replay_transitions(
    batch: TensorDictBase,
    stored_keys: list,
    group: str,
    critic_action: str = "executed",
    correction_penalty: float = 0.0,
) -> TensorDictBase:
    """The transitions of a collected ``batch`` that the replay buffer stores, flattened.

    With the safety layer the env executes a* = proj(ã) of the policy's proposal ã,
    and ``critic_action`` (``safety.critic_action``) says which of the two the critic
    learns Q of. ``executed`` stores a*, as the seeds do. ``proposed`` stores ã under
    ``(group, "action")``, so the layer is part of the environment the critic
    learns: Q(o, ã) is the return of proposing ã, the same action the actor's loss
    Q(o, μ(o)) and the target Q′(o′, μ′(o′)) evaluate. Stored a*, the critic only
    ever sees safe actions, and nothing teaches it that a proposal driving into a
    neighbour is bad while the layer catches it.

    ``correction_penalty`` β > 0 stores the reward r − β‖a* − ã‖ (the evaluation
    reward stays the env's): a proposal the layer has to move costs, so the policy
    learns to propose safe actions itself and leans less on a one-step linear model.
    """
    if critic_action not in CRITIC_ACTIONS:
        raise ConfigError(
            f"safety.critic_action={critic_action!r} is unknown; known: {list(CRITIC_ACTIONS)}"
        )
    transitions = batch.select(*stored_keys)
    if critic_action == "proposed" and (group, "action_raw") in batch.keys(True):
        transitions.set((group, "action"), batch.get((group, "action_raw")))
    correction = batch.get((group, "safety", "correction"), None)
    if correction_penalty and correction is not None:
        reward = ("next", group, "reward")
        transitions.set(reward, transitions.get(reward) - correction_penalty * correction)
    return transitions.reshape(-1)


def replay_keys(env: EnvBase) -> list:
    """The entries of a transition that the loss reads; the rest is not stored.

    Constraint jacobians, metrics and exploration state make up most of a collected
    frame and are not needed for the update, so the buffer holds only these.
    """
    agents = agents_of(env)
    group = agents.group
    step = [(group, "observation"), (group, "action")]
    if agents.has_position:
        step.append((group, "position"))
    nxt = [("next", key) for key in step if key[1] != "action"]
    nxt += [("next", group, key) for key in ("reward", "done", "terminated")]
    nxt += [("next", "done"), ("next", "terminated")]
    return step + nxt


def build_replay_buffer(cfg: DictConfig, env: EnvBase | None = None) -> TensorDictReplayBuffer:
    """Uniform replay over the last ``cfg.buffer.size`` frames, kept as ``cfg.buffer.storage`` says.

    ``memory``: tensors on ``cfg.device``; ``memmap``: memory-mapped files in
    ``cfg.buffer.scratch_dir``, sampled to ``cfg.device``. With ``env``, the frames
    of :func:`replay_keys` are sized from its specs first and a ``buffer.size`` that
    does not fit in the available memory (or the scratch dir's free disk) raises a
    :class:`ConfigError` naming the largest one that does
    (:func:`~torchrl_safe_marl.training.replay.check_storage_size`); the storage
    itself is allocated at the first ``extend``, where a failed allocation raises
    one too.
    """
    storage = cfg.buffer.get("storage", "memory")
    bytes_per_frame = None if env is None else frame_bytes(env, replay_keys(env))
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


def build_stochastic_actor(cfg: DictConfig, env: EnvBase) -> ProbabilisticActor:
    r"""The REINFORCE policy :math:`\pi_\theta(a_i \mid o_i)`, each agent on its own observation.

    A :class:`~torchrl.modules.MultiAgentMLP` (``cfg.algo.num_cells``,
    ``cfg.algo.share_params``) gives the location :math:`\mu_\theta(o_i)`; the scale
    :math:`\sigma` is a learned state-independent parameter per action dimension
    (starting at ``cfg.algo.init_scale``), and the action is drawn from a normal
    truncated to the action box [-1, 1] (TorchRL's
    :class:`~torchrl.modules.TruncatedNormal`):

    .. math::
        \pi_\theta(a_i \mid o_i) \propto
        \mathcal{N}\big(a_i;\, \tanh \mu_\theta(o_i),\, \sigma^2\big),
        \qquad a_i \in [-1, 1]^A.

    Its log-probabilities stay bounded at the edges of the box, where a tanh-squashed
    normal's diverge. The deterministic action of evaluation is the distribution's mean.
    """
    agents = agents_of(env)
    group = agents.group
    network = MultiAgentMLP(
        agents.observation_dim,
        agents.action_dim,
        agents.n_agents,
        centralized=False,
        share_params=cfg.algo.share_params,
        num_cells=list(cfg.algo.num_cells),
        device=cfg.device,
    )
    low, high = action_bounds_from_spec(env.full_action_spec[group, "action"])
    return ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(
                network,
                AddStateIndependentNormalScale(
                    agents.action_dim,
                    scale_mapping="exp",
                    init_value=math.log(cfg.algo.init_scale),
                    device=cfg.device,
                ),
            ),
            in_keys=[(group, "observation")],
            out_keys=[(group, "loc"), (group, "scale")],
        ),
        in_keys=[(group, "loc"), (group, "scale")],
        out_keys=[(group, "action")],
        distribution_class=TruncatedNormal,
        distribution_kwargs={
            "low": low.to(cfg.device),
            "high": high.to(cfg.device),
            "tanh_loc": True,
            "upscale": 1.0,
        },
    )


def build_state_value(cfg: DictConfig, env: EnvBase) -> ValueOperator:
    r"""The REINFORCE baseline :math:`V_\phi(o_i)`: the agent's own observation only.

    Sized by the independent critic's config (``cfg.critic.num_cells``,
    ``cfg.critic.share_params``).
    """
    agents = agents_of(env)
    network = MultiAgentMLP(
        agents.observation_dim,
        1,
        agents.n_agents,
        centralized=False,
        share_params=cfg.critic.share_params,
        num_cells=list(cfg.critic.num_cells),
        device=cfg.device,
    )
    return ValueOperator(
        network,
        in_keys=[(agents.group, "observation")],
        out_keys=[(agents.group, "state_value")],
    )


def build_reinforce_loss(
    cfg: DictConfig, env: EnvBase, actor: ProbabilisticActor, value: ValueOperator
) -> ReinforceLoss:
    r"""TorchRL's :class:`~torchrl.objectives.ReinforceLoss` on every agent's own reward.

    .. math::
        L_\pi = -\,\mathbb{E}\big[\log \pi_\theta(a_{i,t} \mid o_{i,t})\, \hat A_{i,t}\big],
        \qquad L_V = \mathbb{E}\,\ell\big(V_\phi(o_{i,t}),\, \hat G_{i,t}\big)

    with advantages :math:`\hat A` from TorchRL's GAE(γ, λ) estimator
    (``cfg.algo.gamma``, ``cfg.algo.lmbda``; λ = 1 gives the discounted return minus
    the baseline, :math:`\hat A_{i,t} = \sum_k \gamma^k r_{i,t+k} - V_\phi(o_{i,t})`,
    bootstrapped from :math:`V_\phi` where an episode is truncated), normalised over
    the batch when ``cfg.algo.normalize_advantage`` is set.
    """
    group = agents_of(env).group
    loss = ReinforceLoss(actor, value, loss_critic_type=cfg.algo.loss_critic_type)
    loss.set_keys(
        action=(group, "action"),
        reward=(group, "reward"),
        done=(group, "done"),
        terminated=(group, "terminated"),
        value=(group, "state_value"),
        advantage=(group, "advantage"),
        value_target=(group, "value_target"),
    )
    loss.make_value_estimator(
        ValueEstimators.GAE,
        gamma=cfg.algo.gamma,
        lmbda=cfg.algo.lmbda,
        average_gae=cfg.algo.normalize_advantage,
    )
    return loss


def build_reinforce_optimizers(
    cfg: DictConfig, loss: ReinforceLoss
) -> dict[str, torch.optim.Optimizer]:
    """One Adam optimiser for the policy and one for the state-value baseline."""
    return {
        "actor": torch.optim.Adam(
            loss.actor_network_params.values(True, True), lr=cfg.algo.lr_actor
        ),
        "critic": torch.optim.Adam(
            loss.critic_network_params.values(True, True), lr=cfg.algo.lr_critic
        ),
    }
