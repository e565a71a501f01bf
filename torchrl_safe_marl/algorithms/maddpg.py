"""MADDPG and independent DDPG (Lowe et al. 2017), with or without the safety layer.

Deterministic actors μ_i(o_i), an exploration module after them and, for
Safe-MADDPG, the safety layer after the noise (so that exploration is safe too);
critics of ``cfg.critic`` (centralized: MADDPG; independent: DDPG per agent;
k-nearest-neighbour), :class:`~torchrl_safe_marl.objectives.MADDPGLoss` with a TD(0)
target, soft target updates and one Adam optimiser each for actors and critics.
``algo=iddpg`` is this class with the independent critic pinned by its config.

With ``algo.residual=true`` the actors are residual
(:func:`~torchrl_safe_marl.modules.residual.make_residual_actor`): the PD go-to-goal
controller of the state plus a learned correction, for scenarios whose agents have goals
(``swarm``); the stored transitions then also hold the state it reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from omegaconf import MISSING, DictConfig
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import unravel_key
from torchrl.data import ReplayBuffer, TensorSpec
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule, ValueEstimators

from torchrl_safe_marl.algorithms.common import Algorithm
from torchrl_safe_marl.algorithms.config import AlgoConfig, at_least, known, positive, within
from torchrl_safe_marl.envs.groups import Agents, groups_of
from torchrl_safe_marl.envs.scripted import GoToGoalController, scripted_controller
from torchrl_safe_marl.errors import ConfigError, config_section
from torchrl_safe_marl.modules import exploration_class, make_actor, make_critic, make_exploration
from torchrl_safe_marl.modules.residual import RESIDUAL_STATE_KEYS, make_residual_actor
from torchrl_safe_marl.objectives import (
    FusedSoftUpdate,
    MADDPGLoss,
    MultiGroupMADDPGLoss,
    TargetUpdates,
)

# ``algo.critic_action``: which action a stored transition holds when a safety layer acts
CRITIC_ACTIONS = ("executed", "proposed")


@dataclass
class ResidualGainsConfig:
    """``algo.residual_gains`` of ``conf/algo/maddpg.yaml``: the nominal controller's PD gains."""

    position: float = positive()
    velocity: float = at_least(0)


@dataclass
class MADDPGConfig(AlgoConfig):
    """``conf/algo/maddpg.yaml`` and ``iddpg.yaml``: target networks, replay, the layer's
    transitions, residual actors."""

    tau: float = within(0, 1, low_open=True)
    others_actions: str = known("torchrl_safe_marl.objectives.maddpg:OTHERS_ACTIONS")
    policy_reg_coef: float = MISSING
    critic_action: str = known("torchrl_safe_marl.algorithms.maddpg:CRITIC_ACTIONS")
    correction_penalty: float = at_least(0)
    residual: bool = MISSING
    residual_scale: float = positive()
    residual_gains: ResidualGainsConfig = field(default_factory=ResidualGainsConfig)


class MADDPG(Algorithm):
    """Off-policy actor-critic on a replay buffer (see the module docstring).

    With several groups of agents (speaker and listener; adversaries and good agents)
    every group has its actors, exploration and critics, the centralized critic of
    each group sees all groups' observations and actions, and one
    :class:`~torchrl_safe_marl.objectives.MultiGroupMADDPGLoss` trains them together
    (cooperative and competitive groups alike, each on its own reward).
    """

    several_groups = True
    config_class = MADDPGConfig

    @classmethod
    def validate(cls, cfg: DictConfig) -> None:
        """``algo=iddpg`` trains independent learners: its critic is ``independent``.

        (Residual actors need a scenario with goals: the env tells, checked when built.)
        """
        if cfg.algo.name == "iddpg" and cfg.critic.kind != "independent":
            raise ConfigError(
                f"algo=iddpg trains independent learners and needs critic=independent, "
                f"got critic={cfg.critic.kind}"
            )

    def __init__(
        self, cfg: DictConfig, env: EnvBase, safety: TensorDictModuleBase | None = None
    ) -> None:
        super().__init__(cfg, env, safety)
        exploration = cfg.exploration
        # absent from the configs of checkpoints older than the residual actors
        self.residual = bool(cfg.algo.get("residual", False))
        if self.residual:
            check_residual_env(cfg, env)
        self.actors: dict[str, TensorDictModuleBase] = {}
        self.explorations: dict[str, TensorDictModuleBase] = {}
        for group, agents in self.groups.items():
            action_spec = env.full_action_spec[group, "action"]
            with config_section("algo"):
                self.actors[group] = self.build_actor(cfg, agents, action_spec)
            with config_section("exploration"):
                self.explorations[group] = make_exploration(
                    exploration.kind,
                    self.actors[group],
                    action_spec,
                    action_key=(group, "action"),
                    **{key: value for key, value in exploration.items() if key != "kind"},
                )
        actors = list(self.actors.values())
        # one group: the actor itself (the module the checkpoints of one group hold)
        self.actor = actors[0] if len(actors) == 1 else TensorDictSequential(*actors)
        layer = [] if safety is None else [safety]
        noisy = [m for group in self.groups for m in (self.actors[group], self.explorations[group])]
        self.collection_policy = TensorDictSequential(*noisy, *layer)
        self.evaluation_policy = (
            self.actor if safety is None else TensorDictSequential(self.actor, safety)
        )
        self.loss = self.build_loss(cfg, env)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.algo.gamma)
        self.target_updater = self.build_target_updater(cfg)
        self.optimizers = self.build_optimizers(cfg)
        # checked against CRITIC_ACTIONS by the config schema; checkpoints of runs
        # configured before these keys moved to algo/ are only evaluated
        self.critic_action = cfg.algo.get("critic_action", "executed")
        self.correction_penalty = cfg.algo.get("correction_penalty", 0.0)

    def build_actor(
        self, cfg: DictConfig, agents: Agents, action_spec: TensorSpec
    ) -> TensorDictModuleBase:
        """The deterministic actors of one group: μ_θ(o), or with ``cfg.algo.residual``
        the go-to-goal controller plus ``algo.residual_scale`` · μ_θ(o)."""
        network = {
            "group": agents.group,
            "share_params": cfg.algo.share_params,
            "num_cells": list(cfg.algo.num_cells),
            "layer_norm": exploration_class(cfg.exploration.kind).needs_layer_norm,
            "action_spec": action_spec,
            "write_preactivation": cfg.algo.policy_reg_coef > 0,
            "device": cfg.device,
        }
        sizes = (agents.observation_dim, agents.action_dim, agents.n_agents)
        if not self.residual:
            return make_actor(*sizes, **network)
        return make_residual_actor(
            *sizes,
            position_gain=cfg.algo.residual_gains.position,
            velocity_gain=cfg.algo.residual_gains.velocity,
            residual_scale=cfg.algo.residual_scale,
            **network,
        )

    @property
    def exploration(self) -> TensorDictModuleBase:
        """The exploration module of the (first) group."""
        return next(iter(self.explorations.values()))

    def build_loss(self, cfg: DictConfig, env: EnvBase) -> LossModule:
        """MADDPG's loss on the actors and critics of ``cfg.critic``: one
        :class:`MADDPGLoss`, or one per group in a :class:`MultiGroupMADDPGLoss`."""
        losses = {
            group: MADDPGLoss(
                self.actors[group],
                self.build_critic(cfg, env, group),
                group=group,
                others_actions=cfg.algo.others_actions,
                policy_reg_coef=cfg.algo.policy_reg_coef,
            )
            for group in self.groups
        }
        return losses[self.agents.group] if len(losses) == 1 else MultiGroupMADDPGLoss(losses)

    def build_target_updater(self, cfg: DictConfig) -> FusedSoftUpdate | TargetUpdates:
        """Soft updates (rate ``cfg.algo.tau``) of the loss's target networks."""
        if isinstance(self.loss, MultiGroupMADDPGLoss):
            losses = self.loss.group_losses.values()
            return TargetUpdates(*(FusedSoftUpdate(loss, tau=cfg.algo.tau) for loss in losses))
        return FusedSoftUpdate(self.loss, tau=cfg.algo.tau)

    def build_optimizers(self, cfg: DictConfig) -> dict[str, torch.optim.Optimizer]:
        """One Adam each for the actors and the critics (of each group, when several;
        fused: one kernel a network)."""
        if not isinstance(self.loss, MultiGroupMADDPGLoss):
            return {
                "actor": fused_adam(self.loss.actor_network_params, cfg.algo.lr_actor),
                "critic": fused_adam(self.loss.value_network_params, cfg.algo.lr_critic),
            }
        optimizers = {}
        for group, loss in self.loss.group_losses.items():
            optimizers[f"actor_{group}"] = fused_adam(loss.actor_network_params, cfg.algo.lr_actor)
            optimizers[f"critic_{group}"] = fused_adam(
                loss.value_network_params, cfg.algo.lr_critic
            )
        return optimizers

    def build_critic(
        self, cfg: DictConfig, env: EnvBase, group: str | None = None
    ) -> TensorDictModuleBase:
        """The critic of ``cfg.critic`` (centralized, independent or k-nearest-neighbour)
        of ``group`` (the only one by default); a centralized critic also sees the
        other groups."""
        agents = self.groups[group] if group is not None else self.agents
        params = {key: value for key, value in cfg.critic.items() if key != "kind"}
        params["num_cells"] = list(params["num_cells"])
        others = {
            name: (other.n_agents, other.observation_dim, other.action_dim)
            for name, other in self.groups.items()
            if name != agents.group
        }
        if others and cfg.critic.kind == "centralized":
            params["context_groups"] = others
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

    def target_actor_state(self, loss_state: dict) -> dict[str, torch.Tensor] | None:
        """The target actors of ``loss_state``, keyed as :attr:`actor`'s state dict.

        Each group's are those of the first :class:`~.MADDPGLoss` acting for it inside
        :attr:`loss` (the loss itself; the Lagrangian's reward loss;
        ``group_losses.<group>``), under ``target_actor_network_params.``; with several
        groups the actor is the groups' actors in turn (``module.<index>.``).
        """
        owners: dict[str, str] = {}
        for name, module in self.loss.named_modules():
            if isinstance(module, MADDPGLoss):
                owners.setdefault(module.tensor_keys.action[0], f"{name}." if name else "")
        groups = list(self.groups)
        prefixes = {
            f"{owners[group]}target_actor_network_params.": (
                "" if len(groups) == 1 else f"module.{index}."
            )
            for index, group in enumerate(groups)
            if group in owners
        }
        params = {
            renamed + key.removeprefix(prefix): value
            for key, value in loss_state.items()
            for prefix, renamed in prefixes.items()
            if key.startswith(prefix)
        }
        return params or None

    @classmethod
    def replay_keys(cls, groups: dict[str, Agents], *, residual: bool = False) -> list:
        """Observation, action (and positions for the KNN critic), reward and done flags
        of every group; with ``residual`` (``algo.residual``), also the state the residual
        actors' nominal controller reads, at ``s`` and ``s′``: position, velocity and goal
        (the loss recomputes μ(o) + nominal on the replayed states and the target next
        actions on the next ones).

        Constraint jacobians, metrics and exploration state make up most of a
        collected frame and are not read by the update, so they are not stored.
        """
        step, nxt = [], []
        for group, agents in groups.items():
            own = [(group, "observation"), (group, "action")]
            if agents.has_position:
                own.append((group, "position"))
            step += own
            nxt += [("next", key) for key in own if key[1] != "action"]
            nxt += [("next", group, key) for key in ("reward", "done", "terminated")]
        keys = step + nxt + [("next", "done"), ("next", "terminated")]
        return with_residual_state(keys, groups) if residual else keys

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """The stored transitions, flattened, with the action the critic learns Q of.

        With the safety layer the env executes a* = proj(ã) of the policy's proposal ã,
        and ``critic_action`` says which of the two the critic learns Q of.
        ``executed`` stores a*, as the seeds do. ``proposed`` stores ã under
        ``(group, "action")``, so the layer is part of the environment the critic
        learns: Q(o, ã) is the return of proposing ã, the same action the actor's
        loss Q(o, μ(o)) and the target Q′(o′, μ′(o′)) evaluate. Stored a*, the critic
        only ever sees safe actions, and nothing teaches it that a proposal driving
        into a neighbour is bad while the layer catches it.

        ``correction_penalty`` β > 0 stores the reward r − β‖a* − ã‖ (the evaluation
        reward stays the env's): a proposal the layer has to move costs, so the
        policy learns to propose safe actions itself.
        """
        keys = self.replay_keys(self.groups)  # a subclass's own keys (maddpg_lagrangian's cost)
        if self.residual:
            keys = with_residual_state(keys, self.groups)
        transitions = batch.select(*keys)
        for group in self.groups:
            proposal = batch.get(("next", group, "safety", "action_raw"), None)
            if self.critic_action == "proposed" and proposal is not None:
                transitions.set((group, "action"), proposal)
            correction = batch.get(("next", group, "safety", "correction"), None)
            if self.correction_penalty and correction is not None:
                reward = ("next", group, "reward")
                penalized = transitions.get(reward) - self.correction_penalty * correction
                transitions.set(reward, penalized)
        return transitions.reshape(-1)

    def after_collection(self, batch: TensorDictBase) -> None:
        for exploration in self.explorations.values():
            exploration.step(batch.numel())

    def after_updates(self, buffer: ReplayBuffer | None) -> None:
        for exploration in self.explorations.values():
            exploration.after_update(buffer)

    def round_stats(self, batch: TensorDictBase) -> dict[str, float]:
        sigmas = [float(exploration.sigma) for exploration in self.explorations.values()]
        return {"sigma": sum(sigmas) / len(sigmas)}


def with_residual_state(keys: list, groups: dict[str, Agents]) -> list:
    """``keys`` and the state a residual actor reads (position, velocity, goal) of every
    group, at ``s`` and under ``"next"``, those it lacks."""
    step = [(group, name) for group in groups for name in RESIDUAL_STATE_KEYS]
    have = {unravel_key(key) for key in keys}
    return keys + [key for key in step + [("next", *k) for k in step] if key not in have]


def check_residual_env(cfg: DictConfig, env: EnvBase) -> None:
    """Raise :class:`ConfigError` unless every group of ``env`` publishes the state the
    residual actors read (a goal per agent) and the go-to-goal force controller is its
    scenario's (:func:`~torchrl_safe_marl.envs.scripted.scripted_controller`: an action
    that is a force in the world's axes, not the unicycle's speed and turn rate or the
    UAV's pitch and yaw).
    """
    scenario = cfg.env.scenario
    keys = env.observation_spec.keys(True)
    for group in groups_of(env):
        missing = [name for name in RESIDUAL_STATE_KEYS if (group, name) not in keys]
        if missing:
            raise ConfigError(
                f"algo.residual=true acts on top of the go-to-goal controller, which reads each "
                f"agent's {', '.join(missing)}: env.scenario={scenario} publishes no "
                f"{', '.join(repr((group, name)) for name in missing)} (a scenario with goals: swarm)"
            )
        if not isinstance(scripted_controller(scenario, cfg.env, group), GoToGoalController):
            raise ConfigError(
                f"algo.residual=true adds a correction to the go-to-goal force action, which "
                f"env.scenario={scenario} with env.action_format={cfg.env.get('action_format')} "
                "does not take (its action is no force in the world's axes): use env=swarm "
                "with env.action_format=force"
            )


def fused_adam(params: TensorDictParams, lr: float) -> torch.optim.Adam:
    return torch.optim.Adam(params.values(True, True), lr=lr, fused=True)
