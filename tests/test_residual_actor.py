"""Residual actors: MADDPG's actor acting on top of the PD go-to-goal controller (``algo.residual``)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from app_config import TINY_RUN, compose_config, learning_run
from omegaconf import DictConfig
from tensordict.nn import TensorDictSequential
from tensordict.utils import unravel_key
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_safe_marl.algorithms import MADDPG
from torchrl_safe_marl.envs.groups import groups_of
from torchrl_safe_marl.envs.scripted import go_to_goal_action
from torchrl_safe_marl.errors import ConfigError
from torchrl_safe_marl.modules import AdaptiveParamNoise, AgentLinear
from torchrl_safe_marl.modules.residual import make_residual_actor
from torchrl_safe_marl.train import train
from torchrl_safe_marl.training import builders
from torchrl_safe_marl.training.metrics import evaluate

ACTION = ("agents", "action")
SWARM = ["env=swarm", "env.num_envs=4", "algo.residual=true"]
STATE_KEYS = {("agents", name) for name in ("position", "velocity", "goal")}

pytestmark = pytest.mark.usefixtures("single_thread")


def _algorithm(*overrides: str) -> tuple[MADDPG, object]:
    cfg = compose_config([*SWARM, *overrides])
    env = builders.build_env(cfg, seed=0)
    return MADDPG(cfg, env), env


def _nominal(td) -> torch.Tensor:
    agents = td["agents"]
    return go_to_goal_action(agents["position"], agents["velocity"], agents["goal"], 4.0, 1.5)


def _parameters(params) -> list:
    """The (key, parameter) pairs of a loss's parameters, without its buffers."""
    return [(key, p) for key, p in params.items(True, True) if isinstance(p, torch.nn.Parameter)]


def _stored_rollout(algorithm: MADDPG, env, steps: int = 10):
    return algorithm.process_batch(env.rollout(steps, algorithm.collection_policy))


def test_untrained_residual_actor_is_the_go_to_goal_controller_on_swarm_states() -> None:
    algorithm, env = _algorithm()
    rollout = env.rollout(30, algorithm.collection_policy)  # noisy: states off the nominal path
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = algorithm.actor(rollout.exclude(ACTION))[ACTION]
    assert torch.equal(action, _nominal(rollout))
    assert not torch.equal(rollout[ACTION], _nominal(rollout))  # the noise came after it


def test_residual_action_is_the_clipped_sum_of_nominal_and_scaled_correction() -> None:
    torch.manual_seed(0)
    actor = make_residual_actor(24, 2, 8, residual_scale=0.5, zero_init=False)
    algorithm, env = _algorithm()
    rollout = env.rollout(5, algorithm.actor)
    correction = actor[0](rollout.clone())["agents", "action_correction"]
    expected = (_nominal(rollout) + 0.5 * correction).clamp(-1, 1)
    torch.testing.assert_close(actor(rollout.clone())[ACTION], expected)
    assert correction.abs().max() > 0


def test_residual_actor_parameters_are_the_correction_networks_only() -> None:
    algorithm, _ = _algorithm()
    correction, combine = algorithm.actor
    assert list(combine.parameters()) == []  # the nominal controller is a function of the state
    assert {id(p) for p in algorithm.actor.parameters()} == {id(p) for p in correction.parameters()}
    last = [m for m in correction.modules() if isinstance(m, AgentLinear)][-1]
    assert last.weight.abs().max() == 0 and last.bias.abs().max() == 0  # zero-initialised


def test_actor_loss_gradient_reaches_the_correction_network() -> None:
    algorithm, env = _algorithm()
    data = _stored_rollout(algorithm, env)
    loss = algorithm.loss
    loss_actor, _ = loss.loss_actor(data)
    loss_actor.backward()
    grads = {key: p.grad for key, p in _parameters(loss.actor_network_params)}
    assert all(grad is not None and torch.isfinite(grad).all() for grad in grads.values())
    last = sorted(grads, key=str)[-2:]  # the last layer's bias and weight
    assert all(grads[key].abs().max() > 0 for key in last)  # the hidden layers' pass its zeros


def test_actor_loss_gradient_reaches_every_layer_of_a_nonzero_correction() -> None:
    algorithm, env = _algorithm()
    data = _stored_rollout(algorithm, env)
    parameters = _parameters(algorithm.loss.actor_network_params)
    with torch.no_grad():
        for _, param in parameters:
            param.add_(0.1 * torch.randn_like(param))
    algorithm.loss.loss_actor(data)[0].backward()
    for key, param in parameters:
        assert param.grad is not None and param.grad.abs().max() > 0, key


def test_replay_keys_hold_the_nominal_controllers_state_only_with_residual() -> None:
    algorithm, env = _algorithm()
    groups = groups_of(env)
    with_state = {unravel_key(key) for key in MADDPG.replay_keys(groups, residual=True)}
    plain = {unravel_key(key) for key in MADDPG.replay_keys(groups)}
    next_state = {("next", *key) for key in STATE_KEYS}
    assert with_state >= STATE_KEYS | next_state
    assert not plain & (STATE_KEYS - {("agents", "position")})
    assert not plain & (next_state - {("next", "agents", "position")})
    stored = set(_stored_rollout(algorithm, env).keys(True, True))
    assert stored == with_state


def test_plain_maddpg_stores_no_goal_or_velocity() -> None:
    algorithm, env = _algorithm("algo.residual=false")
    stored = set(_stored_rollout(algorithm, env).keys(True, True))
    assert ("agents", "goal") not in stored and ("next", "agents", "velocity") not in stored


def test_param_noise_perturbs_the_correction_network_of_a_residual_actor() -> None:
    algorithm, env = _algorithm("exploration=param_noise")
    noise = algorithm.exploration
    assert isinstance(noise, AdaptiveParamNoise)
    perturbed = {key for key in noise._perturbed_keys}
    assert perturbed and all(key[0] == "module" and key[1] == "0" for key in perturbed)
    assert len(perturbed) == len([p for p in algorithm.actor.parameters()]) - 4  # 2 layer norms
    rollout = env.rollout(5, algorithm.collection_policy)
    assert not torch.allclose(rollout[ACTION], _nominal(rollout))  # the perturbed μ acts
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        clean = TensorDictSequential(algorithm.actor)(rollout.exclude(ACTION))[ACTION]
    assert torch.equal(clean, _nominal(rollout))  # the clean actor is untouched
    distance = noise.adapt(rollout.reshape(-1))
    assert torch.isfinite(distance) and distance > 0


def test_residual_swarm_run_trains_end_to_end(tmp_path: Path) -> None:
    overrides = [
        *TINY_RUN,
        *SWARM,
        "collector.total_frames=2000",
        "eval.episodes=4",
        "env.max_steps=64",
        "logger=none",
    ]
    stats = train(compose_config(overrides, tmp_path))
    assert torch.isfinite(torch.tensor(stats["episode_reward"]))
    assert 0.0 <= stats["reach_rate"] <= 1.0


def test_residual_on_a_scenario_without_goals_fails_in_one_line_naming_it(tmp_path: Path) -> None:
    with pytest.raises(
        ConfigError, match=r"algo\.residual=true.*env\.scenario=navigation"
    ) as error:
        train(compose_config([*TINY_RUN, "algo.residual=true"], tmp_path))
    assert "\n" not in str(error.value)
    assert not (tmp_path / "checkpoints").exists()


def random_policy_metrics(cfg: DictConfig) -> dict[str, float]:
    """The evaluation metrics of uniformly random actions on a run's evaluation worlds
    (``app_config.random_policy_reward``'s episodes, every metric)."""
    eval_env = builders.build_env(cfg, seed=cfg.seed + 10_000, num_envs=cfg.eval.episodes)
    action_spec = eval_env.full_action_spec

    def random_policy(td):
        return td.update(action_spec.rand())

    groups = dict.fromkeys(groups_of(eval_env), {})
    return evaluate(eval_env, random_policy, groups, cfg.env.max_steps)


def nominal_policy_metrics(cfg: DictConfig) -> dict[str, float]:
    """The evaluation metrics of the untrained residual policy behind the run's safety
    layer (the go-to-goal controller, projected) on the run's evaluation worlds."""
    eval_env = builders.build_env(cfg, seed=cfg.seed + 10_000, num_envs=cfg.eval.episodes)
    model, _ = builders.build_constraint_model(cfg, eval_env, fit=False)
    algorithm = MADDPG(cfg, eval_env, builders.build_safety(cfg, eval_env, model))
    groups = dict.fromkeys(groups_of(eval_env), {})
    return evaluate(eval_env, algorithm.evaluation_policy, groups, cfg.env.max_steps)


LEARNING_FRAMES = 20_000
SAFE_SWARM = [
    "env=swarm",
    "env.n_agents=8",
    "algo.residual=true",
    "safety=layer",
    "critic=knn",
    "critic.k=3",
    "collector.init_random_frames=0",
    "train.updates_per_batch=10",
    "buffer.batch_size=256",
    "exploration.annealing_num_steps=20000",
    # the pull of the correction toward zero, toward the nominal controller: with the
    # default 1e-3 a run this short drifts off the goals (its critic cannot yet tell
    # the last tenth of a unit apart)
    "algo.policy_reg_coef=0.1",
]


def test_safe_residual_maddpg_reaches_swarm_goals_better_than_random(tmp_path: Path) -> None:
    """Safe-MADDPG with residual actors on swarm N=8 (KNN critic): a short run reaches the
    goals far better than uniformly random actions, and keeps what the nominal controller
    it starts from reaches behind the layer."""
    overrides = [*SAFE_SWARM, *learning_run(LEARNING_FRAMES), "eval.episodes=100"]
    cfg = compose_config(overrides, tmp_path)
    trained = train(cfg)
    random, nominal = random_policy_metrics(cfg), nominal_policy_metrics(cfg)
    summary = ", ".join(
        f"{name} {trained[name]:.3f} (random {random[name]:.3f}, nominal {nominal[name]:.3f})"
        for name in ("reach_rate", "final_distance", "success_rate")
    )
    assert trained["reach_rate"] > random["reach_rate"] + 0.5, summary
    assert trained["final_distance"] < 0.2 * random["final_distance"], summary
    assert trained["reach_rate"] >= nominal["reach_rate"] - 0.1, summary
