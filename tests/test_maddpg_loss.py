"""Specifications of MADDPGLoss (Lowe et al. 2017)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from torchrl_safe_marl.modules import make_actor, make_critic
from torchrl_safe_marl.objectives import MADDPGLoss

N_AGENTS, N_OBS, N_ACT, BATCH = 3, 6, 2, 32
GAMMA = 0.95
VALUE = ("agents", "state_action_value")
ACTION = ("agents", "action")
ACTOR_WEIGHT = ("module", "0", "module", "layers", "0", "weight")  # [N, hidden, O]

pytestmark = [
    pytest.mark.filterwarnings("ignore:No target network updater"),
    pytest.mark.usefixtures("single_thread"),
]


def _batch(batch: int = BATCH, *, root_done: bool = True, seed: int = 0) -> TensorDict:
    """A replay batch; ``terminated`` at the root [B, 1] or per agent [B, N, 1]."""
    generator = torch.Generator().manual_seed(seed)

    def randn(*shape):
        return torch.randn(*shape, generator=generator)

    terminated = torch.rand(batch, 1, generator=generator) < 0.3
    data = TensorDict(
        {
            "agents": TensorDict(
                {
                    "observation": randn(batch, N_AGENTS, N_OBS),
                    "action": torch.rand(batch, N_AGENTS, N_ACT, generator=generator) * 2 - 1,
                    "position": randn(batch, N_AGENTS, 2),
                },
                [batch, N_AGENTS],
            ),
            "next": TensorDict(
                {
                    "agents": TensorDict(
                        {
                            "observation": randn(batch, N_AGENTS, N_OBS),
                            "position": randn(batch, N_AGENTS, 2),
                            "reward": randn(batch, N_AGENTS, 1),
                        },
                        [batch, N_AGENTS],
                    )
                },
                [batch],
            ),
        },
        batch_size=[batch],
    )
    if root_done:
        data["next", "done"] = terminated.clone()
        data["next", "terminated"] = terminated
    else:
        per_agent = terminated.unsqueeze(-2).expand(batch, N_AGENTS, 1).clone()
        data["next", "agents", "done"] = per_agent.clone()
        data["next", "agents", "terminated"] = per_agent
    return data


def _networks(kind: str = "centralized", *, seed: int = 0, **actor_kwargs):
    torch.manual_seed(seed)
    actor = make_actor(N_OBS, N_ACT, N_AGENTS, **actor_kwargs)
    critic_kwargs = {"k": 2} if kind == "knn" else {}
    critic = make_critic(kind, N_OBS, N_ACT, N_AGENTS, **critic_kwargs)
    return actor, critic


def _loss(actor, critic, **kwargs) -> MADDPGLoss:
    loss = MADDPGLoss(actor, critic, **kwargs)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    return loss


def _perturb_(params: TensorDict, scale: float = 0.3) -> None:
    with torch.no_grad():
        for value in params.values(True, True):
            if value.dtype.is_floating_point:
                value.add_(torch.randn_like(value) * scale)


def _actor_weight_grad(loss: MADDPGLoss, data: TensorDict) -> torch.Tensor:
    loss.zero_grad()
    loss(data.clone())["loss_actor"].backward()
    return loss.actor_network_params.get(ACTOR_WEIGHT).grad.clone()


def test_loss_returns_losses_and_scalar_diagnostics():
    actor, critic = _networks()
    loss = _loss(actor, critic)
    out = loss(_batch())
    assert set(out.keys()) == set(loss.out_keys) >= {"loss_actor", "loss_value", "td_error"}
    assert all(value.shape == () for value in out.values())


def test_critic_target_equals_reward_plus_discounted_target_q_of_target_actions():
    actor, critic = _networks()
    loss = _loss(actor, critic)
    _perturb_(loss.target_actor_network_params)
    _perturb_(loss.target_value_network_params)
    data = _batch()
    torch.testing.assert_close(loss.value_target(data), _expected_target(loss, actor, critic, data))


def _expected_target(loss: MADDPGLoss, actor, critic, data: TensorDict) -> torch.Tensor:
    """y = r + γ (1 - d) Q'(x', μ'(o')), with the target parameters swapped into the networks."""
    next_td = data["next"].clone()
    with torch.no_grad():
        with loss.target_actor_network_params.to_module(actor):
            actor(next_td)
        with loss.target_value_network_params.to_module(critic):
            critic(next_td)
    not_terminated = (~data["next", "terminated"]).to(next_td.get(VALUE).dtype).unsqueeze(-1)
    return data["next", "agents", "reward"] + GAMMA * not_terminated * next_td.get(VALUE)


def test_targets_and_detached_critic_follow_optimiser_steps_and_soft_updates():
    actor, critic = _networks()
    loss = _loss(actor, critic)
    updater = SoftUpdate(loss, tau=0.3)
    optimizer = torch.optim.Adam(loss.parameters(), lr=0.05)
    for seed in range(3):
        out = loss(_batch(seed=seed))
        optimizer.zero_grad()
        (out["loss_actor"] + out["loss_value"]).backward()
        optimizer.step()
        updater.step()
    data = _batch(seed=10)
    torch.testing.assert_close(loss.value_target(data), _expected_target(loss, actor, critic, data))
    # the actor loss sees the current critic: with the policy's own action in every slot
    td = data.clone()
    with torch.no_grad():
        actor(td)
        critic(td)
    loss.others_actions = "policy"
    torch.testing.assert_close(loss.loss_actor(data)[0], -td.get(VALUE).mean())


def test_loss_moved_to_another_dtype_evaluates_with_the_moved_parameters():
    actor, critic = _networks()
    loss = _loss(actor, critic)
    _perturb_(loss.target_value_network_params)
    loss.double()
    data = _batch().apply(lambda x: x.double() if x.is_floating_point() else x)
    out = loss(data)
    assert out["loss_value"].dtype == torch.float64
    torch.testing.assert_close(loss.value_target(data), _expected_target(loss, actor, critic, data))


def test_loaded_state_dict_reaches_the_target_networks():
    trained = _loss(*_networks(seed=0))
    _perturb_(trained.target_actor_network_params)
    _perturb_(trained.target_value_network_params)
    fresh = _loss(*_networks(seed=1))
    data = _batch()
    assert not torch.allclose(fresh.value_target(data), trained.value_target(data))
    fresh.load_state_dict(trained.state_dict())
    torch.testing.assert_close(fresh.value_target(data), trained.value_target(data))


def test_value_loss_is_squared_error_to_the_target():
    actor, critic = _networks()
    loss = _loss(actor, critic)
    _perturb_(loss.target_value_network_params)
    data = _batch()
    prediction = critic(data.clone()).get(VALUE)
    expected = (prediction - loss.value_target(data)).pow(2).mean()
    torch.testing.assert_close(loss(data)["loss_value"], expected)


def test_root_done_is_expanded_to_every_agent():
    actor, critic = _networks()
    loss = _loss(actor, critic)
    _perturb_(loss.target_value_network_params)
    root, per_agent = _batch(root_done=True), _batch(root_done=False)
    assert root["next", "terminated"].any()
    torch.testing.assert_close(loss.value_target(root), loss.value_target(per_agent))


def test_actor_loss_substitutes_each_agents_policy_action_into_the_batch_joint_action():
    actor, critic = _networks()
    loss = _loss(actor, critic)
    data = _batch()
    policy_action = actor(data.clone()).get(ACTION)
    expected = []
    for agent in range(N_AGENTS):
        joint = data.clone()
        joint[ACTION][:, agent] = policy_action[:, agent]
        expected.append(critic(joint).get(VALUE)[:, agent])
    expected = -torch.stack(expected, 1).mean()
    torch.testing.assert_close(loss(data)["loss_actor"], expected)


@pytest.mark.parametrize("substitution", ["auto", "joint"])
@pytest.mark.parametrize("kind", ["centralized", "knn"])
def test_actor_gradient_ignores_other_agents_current_policy(kind, substitution):
    actor, critic = _networks(kind)
    loss = _loss(actor, critic, others_actions="batch", substitution=substitution)
    data = _batch()
    grad = _actor_weight_grad(loss, data)
    with torch.no_grad():
        weights = loss.actor_network_params.get(ACTOR_WEIGHT)
        weights[2].add_(torch.randn_like(weights[2]))  # agent 2's policy changes
    changed_grad = _actor_weight_grad(loss, data)
    assert grad[0].abs().sum() > 0
    torch.testing.assert_close(changed_grad[:2], grad[:2])


def test_actor_gradient_follows_other_agents_current_policy_in_policy_mode():
    actor, critic = _networks("centralized")
    loss = _loss(actor, critic, others_actions="policy")
    data = _batch()
    grad = _actor_weight_grad(loss, data)
    with torch.no_grad():
        weights = loss.actor_network_params.get(ACTOR_WEIGHT)
        weights[2].add_(torch.randn_like(weights[2]))
    changed_grad = _actor_weight_grad(loss, data)
    assert not torch.allclose(changed_grad[0], grad[0])


def test_loss_accepts_plain_torchrl_multiagent_mlp_modules():
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MultiAgentMLP

    torch.manual_seed(0)
    actor = TensorDictModule(
        MultiAgentMLP(N_OBS, N_ACT, N_AGENTS, centralized=False, share_params=False),
        in_keys=[("agents", "observation")],
        out_keys=[ACTION],
    )
    critic = TensorDictModule(
        MultiAgentMLP(N_OBS + N_ACT, 1, N_AGENTS, centralized=True, share_params=False),
        in_keys=[("agents", "observation"), ACTION],
        out_keys=[VALUE],
    )
    loss = _loss(actor, critic)
    data = _batch()
    policy_action = actor(data.clone()).get(ACTION)
    expected = []
    for agent in range(N_AGENTS):
        joint = data.clone()
        joint[ACTION][:, agent] = policy_action[:, agent]
        expected.append(critic(joint).get(VALUE)[:, agent])
    out = loss(data)
    torch.testing.assert_close(out["loss_actor"], -torch.stack(expected, 1).mean())
    assert torch.isfinite(out["loss_value"])


def test_knn_critic_loss_handles_fifty_agents():
    n_agents = 50
    torch.manual_seed(0)
    actor = make_actor(N_OBS, N_ACT, n_agents, share_params=True)
    critic = make_critic("knn", N_OBS, N_ACT, n_agents, k=4)
    data = TensorDict(
        {
            "agents": {
                "observation": torch.randn(16, n_agents, N_OBS),
                "action": torch.rand(16, n_agents, N_ACT) * 2 - 1,
                "position": torch.randn(16, n_agents, 2),
            },
            "next": {
                "agents": {
                    "observation": torch.randn(16, n_agents, N_OBS),
                    "position": torch.randn(16, n_agents, 2),
                    "reward": torch.randn(16, n_agents, 1),
                },
                "done": torch.zeros(16, 1, dtype=torch.bool),
                "terminated": torch.zeros(16, 1, dtype=torch.bool),
            },
        },
        batch_size=[16],
    )
    out = _loss(actor, critic)(data)
    (out["loss_actor"] + out["loss_value"]).backward()
    assert all(torch.isfinite(value) for value in out.values())


@pytest.mark.parametrize("kind", ["centralized", "independent", "knn"])
def test_own_action_and_joint_substitution_give_the_same_loss_and_gradients(kind):
    actor, critic = _networks(kind)
    data = _batch()
    results = []
    for substitution in ("auto", "joint"):
        loss = _loss(actor, critic, substitution=substitution)
        loss.zero_grad()
        loss_actor = loss(data.clone())["loss_actor"]
        loss_actor.backward()
        results.append((loss_actor.detach(), loss.actor_network_params.get(ACTOR_WEIGHT).grad))
    torch.testing.assert_close(results[0][0], results[1][0])
    torch.testing.assert_close(results[0][1], results[1][1])


def test_policy_mode_matches_torchrl_ddpg_actor_loss():
    actor, critic = _networks("centralized")
    data = _batch()
    maddpg = _loss(actor, critic, others_actions="policy")
    ddpg = DDPGLoss(actor, critic)
    ddpg.set_keys(
        state_action_value=VALUE,
        reward=("agents", "reward"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    ddpg_actor_loss, _ = ddpg.loss_actor(data.clone())
    torch.testing.assert_close(maddpg(data)["loss_actor"], ddpg_actor_loss)


def test_policy_regularizer_adds_mean_squared_preactivation():
    actor, critic = _networks(write_preactivation=True)
    data = _batch()
    plain = _loss(actor, critic)(data.clone())["loss_actor"]
    regularized = _loss(actor, critic, policy_reg_coef=1e-3)(data.clone())["loss_actor"]
    preactivation = actor(data.clone()).get(("agents", "action_preact"))
    torch.testing.assert_close(regularized - plain, 1e-3 * preactivation.pow(2).mean())


def test_policy_regularizer_without_preactivation_raises():
    actor, critic = _networks(write_preactivation=False)
    with pytest.raises(KeyError, match="write_preactivation"):
        _loss(actor, critic, policy_reg_coef=1e-3)(_batch())


def test_unknown_others_actions_raises():
    actor, critic = _networks()
    with pytest.raises(ValueError, match="batch.*policy"):
        MADDPGLoss(actor, critic, others_actions="mean")


def test_loss_writes_per_sample_priority():
    actor, critic = _networks()
    data = _batch()
    _loss(actor, critic)(data)
    assert data["td_error"].shape == (BATCH,)


def test_soft_update_moves_target_parameters_towards_online_parameters():
    actor, critic = _networks()
    loss = _loss(actor, critic)
    updater = SoftUpdate(loss, tau=0.25)
    _perturb_(loss.value_network_params)
    online = loss.value_network_params.detach().clone()
    target = loss.target_value_network_params.clone()
    updater.step()
    expected = target.apply(lambda t, o: 0.75 * t + 0.25 * o, online)
    assert not (target == online).all()
    for key, value in expected.items(True, True):
        torch.testing.assert_close(loss.target_value_network_params.get(key), value)


@pytest.mark.parametrize("kind", ["centralized", "independent", "knn"])
def test_value_loss_decreases_over_gradient_steps_on_a_fixed_batch(kind):
    actor, critic = _networks(kind)
    loss = _loss(actor, critic)
    updater = SoftUpdate(loss, tau=0.01)
    actor_optim = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
    critic_optim = torch.optim.Adam(loss.value_network_params.values(True, True), lr=1e-2)
    data = _batch(64)
    first = loss(data.clone())["loss_value"].item()
    for _ in range(300):
        out = loss(data.clone())
        critic_optim.zero_grad()
        actor_optim.zero_grad()
        (out["loss_value"] + out["loss_actor"]).backward()
        torch.nn.utils.clip_grad_norm_(loss.actor_network_params.values(True, True), 0.5)
        critic_optim.step()
        actor_optim.step()
        updater.step()
    last = loss(data.clone())["loss_value"].item()
    assert last < 0.1 * first


def test_loss_trains_on_a_pettingzoo_simple_spread_rollout():
    pytest.importorskip("mpe2")
    from mpe2 import simple_spread_v4
    from tensordict.nn import TensorDictSequential
    from torchrl.envs import InitTracker, PettingZooWrapper, TransformedEnv

    from torchrl_safe_marl.modules import make_exploration

    env = TransformedEnv(
        PettingZooWrapper(
            env=simple_spread_v4.parallel_env(N=3, continuous_actions=True, max_cycles=25)
        ),
        InitTracker(),
    )
    action_spec = env.full_action_spec["agent", "action"]  # [3, 5] in [0, 1]
    torch.manual_seed(0)
    actor = make_actor(18, 5, 3, group="agent", action_spec=action_spec, write_preactivation=True)
    critic = make_critic("centralized", 18, 5, 3, group="agent")
    noise = make_exploration("ou", actor, action_spec, action_key=("agent", "action"))
    rollout = env.rollout(50, TensorDictSequential(actor, noise), break_when_any_done=False)
    assert rollout["next", "agent", "reward"].shape == (50, 3, 1)

    loss = MADDPGLoss(actor, critic, group="agent", policy_reg_coef=1e-3)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    updater = SoftUpdate(loss, tau=0.01)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    before = loss.actor_network_params.detach().clone()
    for _ in range(3):
        out = loss(rollout.clone())
        optim.zero_grad()
        (out["loss_actor"] + out["loss_value"]).backward()
        optim.step()
        updater.step()
    assert all(torch.isfinite(value) for value in out.values())
    assert not (loss.actor_network_params.detach() == before).all()
    action = actor(rollout.clone())["agent", "action"]
    assert action.min() >= 0.0 and action.max() <= 1.0


def test_fused_soft_update_matches_torchrl_soft_update():
    from torchrl_safe_marl.objectives import FusedSoftUpdate

    losses = [_loss(*_networks(seed=0)) for _ in range(2)]
    updaters = [SoftUpdate(losses[0], tau=0.2), FusedSoftUpdate(losses[1], tau=0.2)]
    for loss in losses:
        torch.manual_seed(3)
        _perturb_(loss.actor_network_params)
        _perturb_(loss.value_network_params)
    for _ in range(3):
        for updater in updaters:
            updater.step()
    for name in ("target_actor_network_params", "target_value_network_params"):
        reference, fused = (getattr(loss, name) for loss in losses)
        for key, value in reference.items(True, True):
            torch.testing.assert_close(fused.get(key), value)
    online = losses[1].actor_network_params.get(ACTOR_WEIGHT)
    target = losses[1].target_actor_network_params.get(ACTOR_WEIGHT)
    assert not torch.allclose(online, target)  # three steps of τ = 0.2 leave a gap
