"""The reference training loop: TorchRL's multi-agent DDPG tutorial parts on mpe2.

As in TorchRL's tutorial ``multiagent_competitive_ddpg``: mpe2 ``simple_spread_v4`` (one
world, continuous actions) in ``PettingZooWrapper``, a ``MultiAgentMLP`` actor with
``TanhModule``, ``AdditiveGaussianModule``, a centralized ``MultiAgentMLP`` critic
(``centralized=True, share_params=False``) on the concatenated observation and action,
``DDPGLoss`` (``delay_value=True``, no target actor), ``SoftUpdate``, two Adam optimisers
(one backward and clipping per loss), a ``Collector`` and a ``TensorDictReplayBuffer``
over a ``LazyTensorStorage``; sizes, rates and schedule from our config.
:func:`build_reference` returns them as a :class:`~benchmarks.budgeted_runs.TrainingLoop`
for ``train_throughput.py``.
"""

from __future__ import annotations

import statistics
import warnings
from collections.abc import Callable

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, TensorSpec
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs import EnvBase, ExplorationType, PettingZooWrapper, set_exploration_type
from torchrl.modules import AdditiveGaussianModule, MultiAgentMLP, TanhModule
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from benchmarks.budgeted_runs import TrainingLoop

REFERENCE_GROUP = "agent"  # the group name of TorchRL's PettingZooWrapper over mpe2


def mpe2_simple_spread(n_agents: int, max_steps: int, seed: int) -> EnvBase:
    """mpe2 ``simple_spread_v4`` with continuous actions in TorchRL's ``PettingZooWrapper``."""
    from mpe2 import simple_spread_v4

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = PettingZooWrapper(
            env=simple_spread_v4.parallel_env(
                N=n_agents, continuous_actions=True, max_cycles=max_steps
            )
        )
    env.set_seed(seed)
    return env


def reference_evaluate(
    env: EnvBase, actor: TensorDictModuleBase, episodes: int, max_steps: int
) -> float:
    """Mean over ``episodes`` deterministic episodes of the reward summed over agents and steps."""
    rewards = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, actor)
            rewards.append(rollout.get(("next", REFERENCE_GROUP, "reward")).sum().item())
    return statistics.mean(rewards)


def reference_actor(
    cfg: DictConfig, observation_dim: int, action_spec: TensorSpec
) -> TensorDictSequential:
    """The tutorial's decentralized actor: an MLP per agent, squashed into the action box."""
    group, num_cells = REFERENCE_GROUP, list(cfg.algo.num_cells)
    return TensorDictSequential(
        TensorDictModule(
            MultiAgentMLP(
                n_agent_inputs=observation_dim,
                n_agent_outputs=action_spec.shape[-1],
                n_agents=cfg.env.n_agents,
                centralized=False,
                share_params=cfg.algo.share_params,
                depth=len(num_cells),
                num_cells=num_cells,
                activation_class=torch.nn.ReLU,
            ),
            in_keys=[(group, "observation")],
            out_keys=[(group, "param")],
        ),
        TanhModule(in_keys=[(group, "param")], out_keys=[(group, "action")], spec=action_spec),
    )


def reference_critic(
    cfg: DictConfig, observation_dim: int, action_dim: int
) -> TensorDictSequential:
    """The tutorial's centralized critic of every agent's observation and action."""
    group, critic_cells = REFERENCE_GROUP, list(cfg.critic.num_cells)
    return TensorDictSequential(
        TensorDictModule(
            lambda observation, action: torch.cat([observation, action], dim=-1),
            in_keys=[(group, "observation"), (group, "action")],
            out_keys=[(group, "obs_action")],
        ),
        TensorDictModule(
            MultiAgentMLP(
                n_agent_inputs=observation_dim + action_dim,
                n_agent_outputs=1,
                n_agents=cfg.env.n_agents,
                centralized=True,
                share_params=False,
                depth=len(critic_cells),
                num_cells=critic_cells,
                activation_class=torch.nn.ReLU,
            ),
            in_keys=[(group, "obs_action")],
            out_keys=[(group, "state_action_value")],
        ),
    )


def reference_update(
    cfg: DictConfig, actor: TensorDictModuleBase, critic: TensorDictModuleBase
) -> Callable[[TensorDictBase], None]:
    """The tutorial's DDPG loss, Adam optimizers and soft target update, as one gradient step."""
    group = REFERENCE_GROUP
    loss = DDPGLoss(actor_network=actor, value_network=critic, delay_value=True, loss_function="l2")
    loss.set_keys(
        state_action_value=(group, "state_action_value"),
        reward=(group, "reward"),
        done=(group, "done"),
        terminated=(group, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.algo.gamma)
    target_updater = SoftUpdate(loss, tau=cfg.algo.tau)
    optimizers = {
        "loss_actor": torch.optim.Adam(
            loss.actor_network_params.flatten_keys().values(), lr=cfg.algo.lr_actor
        ),
        "loss_value": torch.optim.Adam(
            loss.value_network_params.flatten_keys().values(), lr=cfg.algo.lr_critic
        ),
    }
    max_grad_norm = cfg.algo.max_grad_norm

    def update(batch: TensorDictBase) -> None:
        # the tutorial's step: one backward, clip and Adam step per loss, then the targets
        losses = loss(batch)
        for name, optimizer in optimizers.items():
            losses[name].backward()
            torch.nn.utils.clip_grad_norm_(optimizer.param_groups[0]["params"], max_grad_norm)
            optimizer.step()
            optimizer.zero_grad()
        target_updater.step()

    return update


def build_reference(cfg: DictConfig) -> TrainingLoop:
    """TorchRL's multi-agent DDPG tutorial parts on mpe2, with our config's sizes and rates."""
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    group = REFERENCE_GROUP
    n_agents, max_steps = cfg.env.n_agents, cfg.env.max_steps
    env = mpe2_simple_spread(n_agents, max_steps, cfg.seed)
    eval_env = mpe2_simple_spread(n_agents, max_steps, cfg.seed + 10_000)
    observation_dim = env.observation_spec[group, "observation"].shape[-1]
    action_spec = env.full_action_spec[group, "action"]

    actor = reference_actor(cfg, observation_dim, action_spec)
    exploration = AdditiveGaussianModule(
        spec=action_spec,
        sigma_init=cfg.exploration.sigma_init,
        sigma_end=cfg.exploration.sigma_end,
        annealing_num_steps=cfg.exploration.annealing_num_steps,
        action_key=(group, "action"),
    )
    critic = reference_critic(cfg, observation_dim, action_spec.shape[-1])
    update = reference_update(cfg, actor, critic)
    collector = Collector(
        env,
        TensorDictSequential(actor, exploration),
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=cfg.collector.total_frames,
        init_random_frames=cfg.collector.init_random_frames or None,
        auto_register_policy_transforms=False,
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.buffer.size),
        sampler=RandomSampler(),
        batch_size=cfg.buffer.batch_size,
    )
    return TrainingLoop(
        name="reference (TorchRL tutorial, mpe2)",
        collector=collector,
        buffer=buffer,
        stored=lambda batch: batch,  # the tutorial stores the whole batch of its group
        update=update,
        after_collection=lambda batch: exploration.step(batch.numel()),
        after_updates=lambda buffer: None,
        evaluate=lambda: reference_evaluate(eval_env, actor, cfg.eval.episodes, max_steps),
    )
