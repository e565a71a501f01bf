"""Specifications of the exploration modules placed after a multi-agent actor."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_safe_marl.modules import (
    AdaptiveParamNoise,
    AgentLayerNorm,
    GaussianNoise,
    OrnsteinUhlenbeckNoise,
    make_actor,
    make_exploration,
)

N_AGENTS, N_OBS, N_ACT, N_ENVS = 3, 6, 2, 8
ACTION = ("agents", "action")
NOISY_KINDS = ["gaussian", "ou", "param_noise"]


pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture
def actor():
    torch.manual_seed(0)
    return make_actor(N_OBS, N_ACT, N_AGENTS, layer_norm=True)


@pytest.fixture
def spec():
    return Bounded(-1.0, 1.0, shape=(N_AGENTS, N_ACT))


def _observations(n_envs: int = N_ENVS, is_init: bool = False) -> TensorDict:
    return TensorDict(
        {
            "agents": TensorDict(
                {"observation": torch.randn(n_envs, N_AGENTS, N_OBS)}, [n_envs, N_AGENTS]
            ),
            "is_init": torch.full((n_envs, 1), is_init),
        },
        batch_size=[n_envs],
    )


def _noise_kwargs(kind: str) -> dict:
    return {"gaussian": {"sigma_init": 0.3}, "ou": {}, "param_noise": {"initial_stddev": 0.2}}[kind]


@pytest.mark.parametrize("kind", NOISY_KINDS)
def test_noise_is_off_under_deterministic_exploration(kind, actor, spec):
    policy = TensorDictSequential(actor, make_exploration(kind, actor, spec, **_noise_kwargs(kind)))
    data = _observations(is_init=True)
    clean = actor(data.clone()).get(ACTION)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = policy(data.clone()).get(ACTION)
    torch.testing.assert_close(action, clean)


@pytest.mark.parametrize("kind", NOISY_KINDS)
def test_noise_changes_the_action_under_random_exploration(kind, actor, spec):
    policy = TensorDictSequential(actor, make_exploration(kind, actor, spec, **_noise_kwargs(kind)))
    data = _observations(is_init=True)
    clean = actor(data.clone()).get(ACTION)
    with set_exploration_type(ExplorationType.RANDOM):
        action = policy(data.clone()).get(ACTION)
    assert action.shape == clean.shape
    assert not torch.allclose(action, clean)
    assert action.abs().max() <= 1.0


def test_make_exploration_none_leaves_the_action_unchanged(actor, spec):
    policy = TensorDictSequential(actor, make_exploration("none", actor, spec))
    data = _observations()
    with set_exploration_type(ExplorationType.RANDOM):
        torch.testing.assert_close(policy(data.clone()).get(ACTION), actor(data).get(ACTION))


def test_make_exploration_unknown_kind_lists_known_kinds(actor, spec):
    with pytest.raises(ValueError, match="gaussian.*none.*ou.*param_noise"):
        make_exploration("epsilon", actor, spec)


@pytest.mark.parametrize(
    ("kind", "params", "message"),
    [
        ("gaussian", {"sigma_init": -0.1}, "sigma_init and sigma_end must be at least 0"),
        ("gaussian", {"annealing_num_steps": 0}, "annealing_num_steps must be positive, got 0"),
        ("ou", {"theta": -1.0}, "theta must be positive .* got -1.0"),
        ("ou", {"dt": 0.0}, "dt must be positive"),
        ("ou", {"eps_end": -0.5}, "eps_init and eps_end must be at least 0"),
        ("ou", {"annealing_num_steps": 0}, "annealing_num_steps must be positive"),
        ("param_noise", {"adoption_coefficient": 1.0}, "adoption_coefficient must exceed 1"),
        ("param_noise", {"initial_stddev": 0.0}, "initial_stddev must be positive"),
        ("param_noise", {"resample_interval": 0}, "resample_interval must be None or at least 1"),
    ],
)
def test_unusable_noise_parameter_is_rejected_naming_it(kind, params, message, actor, spec):
    with pytest.raises(ValueError, match=message):
        make_exploration(kind, actor, spec, **params)


def test_gaussian_sigma_anneals_linearly_with_frames(actor, spec):
    noise = make_exploration(
        "gaussian", actor, spec, sigma_init=0.5, sigma_end=0.1, annealing_num_steps=100
    )
    noise.step(25)
    torch.testing.assert_close(noise.sigma, torch.tensor(0.4))
    noise.step(1000)
    torch.testing.assert_close(noise.sigma, torch.tensor(0.1))


def test_gaussian_step_matches_torchrl_frame_by_frame_annealing(spec):
    from torchrl.modules import AdditiveGaussianModule

    kwargs = {"sigma_init": 0.5, "sigma_end": 0.1, "annealing_num_steps": 1000}
    noise = GaussianNoise(spec, **kwargs)
    reference = AdditiveGaussianModule(spec, action_key=ACTION, **kwargs)
    for frames in (1, 137, 400):
        noise.step(frames)
        reference.step(frames)
        torch.testing.assert_close(noise.sigma, reference.sigma)


def test_ou_step_matches_torchrl_frame_by_frame_annealing(spec):
    from torchrl.modules import OrnsteinUhlenbeckProcessModule

    kwargs = {"eps_init": 1.0, "eps_end": 0.1, "annealing_num_steps": 1000}
    noise = OrnsteinUhlenbeckNoise(spec, **kwargs)
    reference = OrnsteinUhlenbeckProcessModule(spec, action_key=ACTION, **kwargs)
    for frames in (1, 137, 2000):
        noise.step(frames)
        reference.step(frames)
        torch.testing.assert_close(noise.eps, reference.eps)


def test_ou_resets_only_the_envs_whose_is_init_is_set(spec):
    ou = OrnsteinUhlenbeckNoise(spec, sigma=1e-6, theta=0.15, dt=1.0)
    data = _observations(n_envs=4)
    data["agents", "action"] = torch.zeros(4, N_AGENTS, N_ACT)
    data["_ou_prev_noise"] = torch.full((4, N_AGENTS, N_ACT), 0.5)
    data["_ou_steps"] = torch.full((4, N_AGENTS), 7)
    data["is_init"] = torch.tensor([[True], [False], [True], [False]])  # root flag [B, 1]
    with set_exploration_type(ExplorationType.RANDOM):
        out = ou(data)
    noise = out["_ou_prev_noise"]
    torch.testing.assert_close(noise[[0, 2]], torch.zeros(2, N_AGENTS, N_ACT), atol=1e-4, rtol=0)
    torch.testing.assert_close(
        noise[[1, 3]], torch.full((2, N_AGENTS, N_ACT), 0.5 * (1 - 0.15)), atol=1e-4, rtol=0
    )
    assert torch.equal(out["_ou_steps"][:, 0], torch.tensor([1, 8, 1, 8]))


def test_ou_noise_is_correlated_across_steps(spec):
    ou = OrnsteinUhlenbeckNoise(spec)
    data = _observations(n_envs=2000)
    data["agents", "action"] = torch.zeros(2000, N_AGENTS, N_ACT)
    with set_exploration_type(ExplorationType.RANDOM):
        first = ou(data)["_ou_prev_noise"].clone()
        data["is_init"].fill_(False)
        second = ou(data)["_ou_prev_noise"]
    correlation = torch.corrcoef(torch.stack([first.flatten(), second.flatten()]))[0, 1]
    assert correlation > 0.5


def test_ou_sigma_is_scaled_by_annealed_eps(spec):
    ou = OrnsteinUhlenbeckNoise(spec, sigma=0.3, eps_init=1.0, eps_end=0.5, annealing_num_steps=10)
    ou.step(5)
    torch.testing.assert_close(ou.sigma, torch.tensor(0.75 * 0.3))


def _layer_norm_params(noise: AdaptiveParamNoise):
    actor_mlp = noise.actor.module[0].module
    ln_indices = [
        name
        for name, module in actor_mlp.layers.named_children()
        if isinstance(module, AgentLayerNorm)
    ]
    assert ln_indices
    prefix = ("module", "0", "module", "layers")
    return [prefix + (index, leaf) for index in ln_indices for leaf in ("weight", "bias")]


def test_param_noise_leaves_layer_norm_parameters_unperturbed(actor):
    noise = AdaptiveParamNoise(actor, initial_stddev=0.5)
    clean = TensorDict.from_module(actor)
    for key in _layer_norm_params(noise):
        torch.testing.assert_close(noise.perturbed_params.get(key), clean.get(key))
    linear_weight = ("module", "0", "module", "layers", "0", "weight")
    assert not torch.allclose(noise.perturbed_params.get(linear_weight), clean.get(linear_weight))


def test_param_noise_on_a_torchrl_multiagent_mlp_actor_leaves_layer_norm_unperturbed():
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MultiAgentMLP

    mlp = MultiAgentMLP(
        N_OBS,
        N_ACT,
        N_AGENTS,
        centralized=False,
        share_params=False,
        depth=1,
        num_cells=[16],
        norm_class=torch.nn.LayerNorm,
        norm_kwargs={"normalized_shape": 16},
    )
    actor = TensorDictModule(mlp, in_keys=[("agents", "observation")], out_keys=[ACTION])
    noise = AdaptiveParamNoise(actor, initial_stddev=0.5)
    clean = TensorDict.from_module(actor)
    norm = ("module", "params", "1", "weight")
    torch.testing.assert_close(noise.perturbed_params.get(norm), clean.get(norm))
    weight = ("module", "params", "0", "weight")
    assert not torch.allclose(noise.perturbed_params.get(weight), clean.get(weight))


def test_param_noise_perturbation_has_standard_deviation_sigma(actor):
    noise = AdaptiveParamNoise(actor, initial_stddev=0.3)
    key = ("module", "0", "module", "layers", "3", "weight")  # 64 x 64 per agent
    difference = noise.perturbed_params.get(key) - TensorDict.from_module(actor).get(key)
    assert abs(difference.std().item() - 0.3) < 0.02


def test_param_noise_action_is_consistent_until_resampled(actor):
    noise = AdaptiveParamNoise(actor, initial_stddev=0.2, is_init_key=None)
    policy = TensorDictSequential(actor, noise)
    data = _observations()
    with set_exploration_type(ExplorationType.RANDOM):
        first = policy(data.clone()).get(ACTION)
        again = policy(data.clone()).get(ACTION)
        noise.resample()
        resampled = policy(data.clone()).get(ACTION)
    torch.testing.assert_close(first, again)
    assert not torch.allclose(first, resampled)


def test_param_noise_resamples_when_an_episode_starts(actor):
    noise = AdaptiveParamNoise(actor, initial_stddev=0.2)
    before = noise.perturbed_params.clone()
    with set_exploration_type(ExplorationType.RANDOM):
        noise(_observations(is_init=False))
        unchanged = noise.perturbed_params.clone()
        noise(_observations(is_init=True))
    assert (unchanged == before).all()
    assert not (noise.perturbed_params == before).all()


def test_param_noise_resamples_every_interval_frames(actor):
    noise = AdaptiveParamNoise(actor, initial_stddev=0.2, resample_interval=20, is_init_key=None)
    before = noise.perturbed_params.clone()
    with set_exploration_type(ExplorationType.RANDOM):
        noise(_observations(n_envs=8))
        noise(_observations(n_envs=8))
        assert (noise.perturbed_params == before).all()
        noise(_observations(n_envs=8))
    assert not (noise.perturbed_params == before).all()
    assert noise.frames.item() == 24


def test_param_noise_adapt_grows_sigma_when_actions_are_too_close(actor):
    noise = AdaptiveParamNoise(actor, initial_stddev=0.1, desired_action_stddev=10.0)
    distance = noise.adapt(_observations(n_envs=64))
    assert distance < 10.0
    torch.testing.assert_close(noise.sigma, torch.tensor(0.1 * 1.01))


def test_param_noise_adapt_shrinks_sigma_when_actions_are_too_far(actor):
    noise = AdaptiveParamNoise(actor, initial_stddev=0.1, desired_action_stddev=1e-6)
    distance = noise.adapt(_observations(n_envs=64))
    assert distance > 1e-6
    torch.testing.assert_close(noise.sigma, torch.tensor(0.1 / 1.01))


def test_param_noise_adapt_measures_root_mean_square_action_distance(actor):
    noise = AdaptiveParamNoise(actor)
    noise.sigma.zero_()  # σ = 0: the perturbed actor is the clean one
    assert noise.adapt(_observations(n_envs=16)).item() == 0.0
    assert noise.last_distance.item() == 0.0


def test_param_noise_adaptation_converges_towards_the_target_distance(actor):
    noise = AdaptiveParamNoise(actor, initial_stddev=1.0, desired_action_stddev=0.2)
    observations = _observations(n_envs=256)
    distances = torch.stack([noise.adapt(observations) for _ in range(500)])
    assert noise.sigma < 0.1
    assert 0.15 < distances[-100:].mean() < 0.25


def test_param_noise_state_dict_round_trip_restores_sigma(actor):
    noise = AdaptiveParamNoise(actor, initial_stddev=0.1, desired_action_stddev=10.0)
    for _ in range(5):
        noise.adapt(_observations())
    restored = AdaptiveParamNoise(actor, initial_stddev=0.1)
    restored.load_state_dict(noise.state_dict())
    torch.testing.assert_close(restored.sigma, noise.sigma)
    assert (restored.perturbed_params == noise.perturbed_params).all()
    assert "sigma" in noise.state_dict()


@pytest.mark.parametrize("kind", ["gaussian", "ou"])
def test_action_noise_state_dict_round_trip_restores_sigma(kind, actor, spec):
    kwargs = (
        {"sigma_init": 1.0, "sigma_end": 0.2, "annealing_num_steps": 10}
        if kind == "gaussian"
        else {"eps_init": 1.0, "eps_end": 0.2, "annealing_num_steps": 10}
    )
    noise = make_exploration(kind, actor, spec, **kwargs)
    noise.step(4)
    restored = make_exploration(kind, actor, spec, **kwargs)
    restored.load_state_dict(noise.state_dict())
    torch.testing.assert_close(restored.sigma, noise.sigma)
    assert not torch.allclose(restored.sigma, make_exploration(kind, actor, spec, **kwargs).sigma)


@pytest.mark.parametrize("kind", NOISY_KINDS)
def test_exploration_runs_in_a_pettingzoo_mpe_rollout(kind):
    pytest.importorskip("mpe2")
    from mpe2 import simple_spread_v4
    from torchrl.envs import InitTracker, PettingZooWrapper, TransformedEnv

    env = TransformedEnv(
        PettingZooWrapper(
            env=simple_spread_v4.parallel_env(N=3, continuous_actions=True, max_cycles=5)
        ),
        InitTracker(),
    )
    action_spec = env.full_action_spec["agent", "action"]
    mpe_actor = make_actor(18, 5, 3, group="agent", action_spec=action_spec, layer_norm=True)
    noise = make_exploration(
        kind, mpe_actor, action_spec, action_key=("agent", "action"), **_noise_kwargs(kind)
    )
    rollout = env.rollout(8, TensorDictSequential(mpe_actor, noise), break_when_any_done=False)
    action = rollout["agent", "action"]
    assert action.shape == (8, 3, 5)
    assert action.min() >= 0.0 and action.max() <= 1.0
    if kind == "ou":
        assert rollout["_ou_steps"][:, 0].tolist() == [1, 2, 3, 4, 5, 1, 2, 3]
