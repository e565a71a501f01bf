"""Specifications of the centralized, independent and k-nearest-neighbour critics."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode  # records backward operators too
from torch.utils._pytree import tree_flatten

from torchrl_safe_marl.modules import (
    CentralizedCritic,
    IndependentCritic,
    KNNCritic,
    critics,
    make_critic,
)
from torchrl_safe_marl.modules.critics import _align_leading

N_OBS, N_ACT = 6, 2
VALUE = ("agents", "state_action_value")


pytestmark = pytest.mark.usefixtures("single_thread")


def _batch(n_agents: int, batch: int = 5, seed: int = 0) -> TensorDict:
    generator = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "agents": TensorDict(
                {
                    "observation": torch.randn(batch, n_agents, N_OBS, generator=generator),
                    "action": torch.rand(batch, n_agents, N_ACT, generator=generator) * 2 - 1,
                    "position": torch.randn(batch, n_agents, 2, generator=generator),
                },
                batch_size=[batch, n_agents],
            )
        },
        batch_size=[batch],
    )


def _critic(kind: str, n_agents: int, **kwargs):
    if kind == "knn":
        kwargs.setdefault("k", 2)
    return make_critic(kind, N_OBS, N_ACT, n_agents, **kwargs)


def _n_parameters(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("kind", ["centralized", "independent", "knn"])
def test_critic_writes_one_value_per_agent(kind):
    critic = _critic(kind, n_agents=4)
    out = critic(_batch(4))
    assert out.get(VALUE).shape == (5, 4, 1)


@pytest.mark.parametrize("kind", ["centralized", "independent", "knn"])
def test_critic_accepts_extra_leading_dims(kind):
    critic = _critic(kind, n_agents=4)
    data = _batch(4, batch=6).reshape(2, 3)
    value = critic(data.clone()).get(VALUE)
    flat_value = critic(data.reshape(6)).get(VALUE)
    assert value.shape == (2, 3, 4, 1)
    torch.testing.assert_close(value.reshape(6, 4, 1), flat_value)


@pytest.mark.parametrize("kind", ["centralized", "independent", "knn"])
def test_action_with_substitution_dim_broadcasts_the_observation(kind):
    critic = _critic(kind, n_agents=4)
    data = _batch(4)
    joint_action = torch.rand(5, 3, 4, N_ACT)  # 3 joint actions for each observation
    broadcast = data.clone()
    broadcast["agents"] = TensorDict(
        {
            "observation": data["agents", "observation"],
            "position": data["agents", "position"],
        },
        batch_size=[5],
    )
    broadcast["agents", "action"] = joint_action
    value = critic(broadcast).get(VALUE)
    expanded = data.unsqueeze(1).expand(5, 3).clone()
    expanded["agents", "action"] = joint_action
    assert value.shape == (5, 3, 4, 1)
    torch.testing.assert_close(value, critic(expanded).get(VALUE))


@pytest.mark.parametrize("kind", ["centralized", "independent", "knn"])
def test_own_action_key_substitutes_only_each_agents_own_action(kind):
    n_agents = 4
    critic = _critic(kind, n_agents=n_agents)
    data = _batch(n_agents)
    own_action = torch.rand(5, n_agents, N_ACT) * 2 - 1
    with_own = data.clone()
    with_own.set(critic.own_action_key, own_action)
    value = critic(with_own).get(VALUE)  # [5, N, 1]
    for agent in range(n_agents):
        substituted = data.clone()
        substituted["agents", "action"][:, agent] = own_action[:, agent]
        expected = critic(substituted).get(VALUE)[:, agent]
        torch.testing.assert_close(value[:, agent], expected)


def test_centralized_value_depends_on_other_agents_actions():
    critic = CentralizedCritic(N_OBS, N_ACT, n_agents=3)
    data = _batch(3)
    changed = data.clone()
    changed["agents", "action"][:, 2] += 1.0
    value, changed_value = critic(data).get(VALUE), critic(changed).get(VALUE)
    assert not torch.allclose(value[:, 0], changed_value[:, 0])


def test_independent_value_ignores_other_agents():
    critic = IndependentCritic(N_OBS, N_ACT, n_agents=3)
    data = _batch(3)
    changed = data.clone()
    changed["agents", "action"][:, 2] += 1.0
    changed["agents", "observation"][:, 2] += 1.0
    value, changed_value = critic(data).get(VALUE), critic(changed).get(VALUE)
    torch.testing.assert_close(value[:, :2], changed_value[:, :2])
    assert not torch.allclose(value[:, 2], changed_value[:, 2])


def test_centralized_critic_has_the_parameters_of_a_centralized_multiagent_mlp():
    from torchrl.modules import MultiAgentMLP

    n_agents = 3
    critic = CentralizedCritic(N_OBS, N_ACT, n_agents=n_agents)
    reference = MultiAgentMLP(
        N_OBS + N_ACT,
        1,
        n_agents,
        centralized=True,
        share_params=False,
        depth=2,
        num_cells=64,
    )
    assert _n_parameters(critic) == _n_parameters(reference)


def test_knn_neighbours_are_the_k_nearest_other_agents_nearest_first():
    critic = KNNCritic(N_OBS, N_ACT, n_agents=5, k=3)
    position = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [7.0, 0.0], [12.0, 0.0]])
    neighbours = critic.neighbours(position)
    expected = torch.tensor([[1, 2, 3], [0, 2, 3], [1, 0, 3], [2, 4, 1], [3, 2, 1]])
    assert torch.equal(neighbours, expected)


def test_knn_value_ignores_agents_beyond_the_k_nearest():
    critic = KNNCritic(N_OBS, N_ACT, n_agents=4, k=1)
    data = _batch(4, batch=1)
    data["agents", "position"] = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [5.0, 0.0], [20.0, 0.0]]])
    far = data.clone()
    far["agents", "observation"][:, 3] += 1.0
    far["agents", "action"][:, 3] = -far["agents", "action"][:, 3]
    near = data.clone()
    near["agents", "observation"][:, 1] += 1.0
    value = critic(data.clone()).get(VALUE)
    torch.testing.assert_close(critic(far).get(VALUE)[:, :2], value[:, :2])
    assert not torch.allclose(critic(near).get(VALUE)[:, 0], value[:, 0])


def test_knn_reads_positions_from_an_observation_slice():
    critic = KNNCritic(N_OBS, N_ACT, n_agents=4, k=2, position_slice=(2, 4))
    data = _batch(4)
    from_key = KNNCritic(N_OBS, N_ACT, n_agents=4, k=2)
    from_key.load_state_dict(critic.state_dict())
    data["agents", "position"] = data["agents", "observation"][..., 2:4]
    assert ("agents", "position") not in critic.in_keys
    torch.testing.assert_close(critic(data.clone()).get(VALUE), from_key(data.clone()).get(VALUE))


def test_shared_knn_input_and_parameter_count_do_not_grow_with_n_agents():
    small = KNNCritic(N_OBS, N_ACT, n_agents=5, k=3)
    large = KNNCritic(N_OBS, N_ACT, n_agents=50, k=3)
    assert _n_parameters(small) == _n_parameters(large)
    first_layer_small = next(m for m in small.modules() if isinstance(m, torch.nn.Linear))
    first_layer_large = next(m for m in large.modules() if isinstance(m, torch.nn.Linear))
    assert first_layer_small.in_features == first_layer_large.in_features == 4 * (N_OBS + N_ACT)


def test_knn_critic_handles_fifty_agents():
    critic = KNNCritic(N_OBS, N_ACT, n_agents=50, k=5)
    value = critic(_batch(50, batch=64)).get(VALUE)
    assert value.shape == (64, 50, 1)
    assert torch.isfinite(value).all()


def test_per_agent_knn_critic_has_one_network_per_agent():
    shared = KNNCritic(N_OBS, N_ACT, n_agents=6, k=2, share_params=True)
    per_agent = KNNCritic(N_OBS, N_ACT, n_agents=6, k=2, share_params=False)
    assert _n_parameters(per_agent) == 6 * _n_parameters(shared)
    assert per_agent(_batch(6)).get(VALUE).shape == (5, 6, 1)


@pytest.mark.parametrize("k", [0, 4, 7])
def test_knn_with_unusable_k_raises_naming_k_and_n(k):
    with pytest.raises(ValueError, match=rf"k={k}.*n_agents=4"):
        KNNCritic(N_OBS, N_ACT, n_agents=4, k=k)


def test_make_critic_unknown_kind_lists_known_kinds():
    with pytest.raises(ValueError, match="centralized.*independent.*knn"):
        make_critic("attention", N_OBS, N_ACT, 3)


def _replay_batch(n_agents: int, batch: int = 8, seed: int = 0) -> TensorDict:
    """A replay minibatch (x, a, r, x') with positions at x and x'."""
    data = _batch(n_agents, batch, seed)
    following = _batch(n_agents, batch, seed + 1)["agents"].exclude("action")
    following["reward"] = torch.randn(batch, n_agents, 1)
    data["next"] = TensorDict(
        {
            "agents": following,
            "done": torch.zeros(batch, 1, dtype=torch.bool),
            "terminated": torch.zeros(batch, 1, dtype=torch.bool),
        },
        batch_size=[batch],
    )
    return data


class _PerCallSearchKNNCritic(KNNCritic):
    """The KNN critic as it was before the loss shared its neighbours: a search per call.

    It broadcasts the positions to the actions, searches them with a full sort and
    offers the loss no ``find_neighbours``, so that every critic call searches; it
    gathers the neighbours found as the critic does.
    """

    find_neighbours = None

    def _value(self, tensordict, observation, action, own_action):
        if self.position_slice is not None:
            position = observation[..., self.position_slice[0] : self.position_slice[1]]
        else:
            position = _align_leading(tensordict.get(self.position_key), action)
        distance = (position.unsqueeze(-2) - position.unsqueeze(-3)).pow(2).sum(-1)
        distance = distance.masked_fill(torch.eye(position.shape[-2], dtype=torch.bool), torch.inf)
        index = distance.argsort(dim=-1, stable=True)[..., : self.k]  # [*, N, k]
        searched = TensorDict({self.neighbour_index_key: index})
        return super()._value(searched, observation, action, own_action)


def _update(critic: KNNCritic, data: TensorDict, **loss_kwargs) -> dict[str, torch.Tensor]:
    """The losses of one MADDPG update and the gradients of every parameter."""
    from torchrl.objectives import ValueEstimators

    from torchrl_safe_marl.modules import make_actor
    from torchrl_safe_marl.objectives import MADDPGLoss

    torch.manual_seed(0)
    actor = make_actor(N_OBS, N_ACT, critic.n_agents, write_preactivation=True)
    loss = MADDPGLoss(actor, critic, policy_reg_coef=1e-3, **loss_kwargs)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.95)
    out = loss(data.clone())
    (out["loss_actor"] + out["loss_value"]).backward()
    grads = {
        f"grad_{'.'.join(key)}": value.grad
        for key, value in loss.named_parameters()
        if value.grad is not None
    }
    assert grads
    return {**out.to_dict(), **grads}


@pytest.mark.filterwarnings("ignore:No target network updater")
@pytest.mark.parametrize(
    ("substitution", "others_actions", "position_slice"),
    [
        ("auto", "batch", None),
        ("joint", "batch", None),
        ("auto", "policy", None),
        ("auto", "batch", (2, 4)),
    ],
)
def test_loss_with_neighbours_found_once_equals_the_per_call_search(
    substitution, others_actions, position_slice
):
    n_agents = 7
    shared = KNNCritic(N_OBS, N_ACT, n_agents, k=3, position_slice=position_slice)
    per_call = _PerCallSearchKNNCritic(N_OBS, N_ACT, n_agents, k=3, position_slice=position_slice)
    per_call.load_state_dict(shared.state_dict())
    data = _replay_batch(n_agents)
    kwargs = {"substitution": substitution, "others_actions": others_actions}
    expected = _update(per_call, data, **kwargs)
    result = _update(shared, data, **kwargs)
    assert result.keys() == expected.keys()
    for name, value in expected.items():
        assert torch.equal(result[name], value), name


@pytest.mark.filterwarnings("ignore:No target network updater")
@pytest.mark.parametrize(
    ("substitution", "others_actions"), [("auto", "batch"), ("joint", "batch"), ("auto", "policy")]
)
def test_one_update_searches_the_neighbours_once_per_state(substitution, others_actions):
    from unittest import mock

    critic = KNNCritic(N_OBS, N_ACT, n_agents=6, k=2)
    data = _replay_batch(6)
    with mock.patch.object(
        KNNCritic, "neighbours", autospec=True, side_effect=KNNCritic.neighbours
    ) as search:
        _update(critic, data, substitution=substitution, others_actions=others_actions)
    searched = [call.args[1] for call in search.call_args_list]  # the positions searched
    assert len(searched) == 2
    assert torch.equal(searched[0], data["agents", "position"])
    assert torch.equal(searched[1], data["next", "agents", "position"])


def test_knn_critic_reads_a_given_neighbour_index_instead_of_searching():
    critic = KNNCritic(N_OBS, N_ACT, n_agents=5, k=2)
    data = _batch(5)
    farthest = critic.neighbours(-data["agents", "position"].flip(-2))  # any other valid index
    assert not torch.equal(farthest, critic.find_neighbours(data))
    given = data.clone()
    given[critic.neighbour_index_key] = farthest
    with torch.no_grad():
        value = critic(given).get(VALUE)
        features = torch.cat([data["agents", "observation"], data["agents", "action"]], -1)
        rows = torch.arange(5).view(5, 1, 1)
        inputs = torch.cat([features, features[rows, farthest].flatten(-2)], -1)
        torch.testing.assert_close(value, critic.net(inputs))


def test_knn_critic_alone_searches_the_neighbours_itself():
    critic = KNNCritic(N_OBS, N_ACT, n_agents=5, k=2)
    data = _batch(5)
    given = data.clone()
    given[critic.neighbour_index_key] = critic.find_neighbours(data)
    assert torch.equal(critic(data.clone()).get(VALUE), critic(given).get(VALUE))


class _PoolGatherKNNCritic(KNNCritic):
    """The KNN critic as it gathered before: from a pool ``[*, N, N, F]`` of every agent's row."""

    def _value(self, tensordict, observation, action, own_action):
        index = tensordict.get(self.neighbour_index_key, None)
        if index is None:
            index = self.find_neighbours(tensordict)
        index = _align_leading(index, action)  # [*, N, k]
        features = torch.cat([observation, action], -1)  # [*, N, F]
        n_agents, n_features = features.shape[-2:]
        pool = features.unsqueeze(-3).expand(*features.shape[:-2], n_agents, n_agents, n_features)
        neighbour_features = pool.gather(-2, index.unsqueeze(-1).expand(*index.shape, n_features))
        own = features if own_action is None else torch.cat([observation, own_action], -1)
        return self.net(torch.cat([own, neighbour_features.flatten(-2)], -1))


# leading dims of the observation and of the action: a batch [S], a batch of
# sequences [S, T], and T joint actions for each of S observations (as the loss passes)
_LAYOUTS = {"batch": ((4,), (4,)), "batch_time": ((4, 3), (4, 3)), "substituted": ((4,), (4, 3))}


def _gather_case(n_agents: int, k: int, layout: str):
    """A critic, its pool-gathering twin, and leaf observation and action requiring grad."""
    observation_dims, action_dims = _LAYOUTS[layout]
    critic = KNNCritic(N_OBS, N_ACT, n_agents, k=k)
    reference = _PoolGatherKNNCritic(N_OBS, N_ACT, n_agents, k=k)
    reference.load_state_dict(critic.state_dict())
    generator = torch.Generator().manual_seed(n_agents)
    observation = torch.randn(*observation_dims, n_agents, N_OBS, generator=generator)
    action = torch.rand(*action_dims, n_agents, N_ACT, generator=generator) * 2 - 1
    position = torch.randn(*observation_dims, n_agents, 2, generator=generator)
    return critic, reference, observation.requires_grad_(), action.requires_grad_(), position


def _knn_value(critic, observation, action, position) -> torch.Tensor:
    data = TensorDict(
        {
            "agents": {"observation": observation, "action": action, "position": position},
        },
        batch_size=[],
    )
    return critic(data).get(VALUE)


@pytest.mark.parametrize("layout", list(_LAYOUTS))
@pytest.mark.parametrize(("n_agents", "k"), [(5, 2), (64, 6)])
def test_knn_neighbour_gather_equals_the_pool_gather_in_values(n_agents, k, layout):
    critic, reference, observation, action, position = _gather_case(n_agents, k, layout)
    value = _knn_value(critic, observation, action, position)
    assert value.shape == (*_LAYOUTS[layout][1], n_agents, 1)
    assert torch.equal(value, _knn_value(reference, observation, action, position))


@pytest.mark.parametrize("layout", list(_LAYOUTS))
@pytest.mark.parametrize(("n_agents", "k"), [(5, 2), (64, 6)])
def test_knn_neighbour_gather_equals_the_pool_gather_in_gradients(n_agents, k, layout):
    critic, reference, observation, action, position = _gather_case(n_agents, k, layout)
    weight = torch.randn(*_LAYOUTS[layout][1], n_agents, 1)  # a generic upstream gradient
    gradients = {}
    for module in (critic, reference):
        value = _knn_value(module, observation, action, position)
        gradients[module] = torch.autograd.grad((value * weight).sum(), [observation, action])
    for gradient, expected in zip(gradients[critic], gradients[reference], strict=True):
        assert gradient.abs().sum() > 0
        torch.testing.assert_close(gradient, expected)


class _LargestTensor(TorchDispatchMode):
    """Records the most elements of any tensor an operator returns, forward and backward."""

    def __init__(self) -> None:
        super().__init__()
        self.numel = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for leaf in tree_flatten(out)[0]:
            if isinstance(leaf, torch.Tensor):
                self.numel = max(self.numel, leaf.numel())
        return out


def _largest_tensor_of_an_update(critic: KNNCritic, n_agents: int, batch: int) -> int:
    """The largest tensor of the critic's forward and backward, neighbours given."""
    data = _batch(n_agents, batch=batch)
    data[critic.neighbour_index_key] = critic.find_neighbours(data)  # the search: N x N, apart
    data["agents", "observation"].requires_grad_()
    data["agents", "action"].requires_grad_()
    with _LargestTensor() as probe:
        critic(data).get(VALUE).sum().backward()
    assert data["agents", "observation"].grad is not None
    return probe.numel


def test_largest_tensor_probe_sees_the_pool_of_the_pool_gather():
    n_agents, batch = 256, 8
    critic = _PoolGatherKNNCritic(N_OBS, N_ACT, n_agents, k=6)
    assert _largest_tensor_of_an_update(critic, n_agents, batch) >= batch * n_agents**2


def test_knn_critic_forward_and_backward_make_no_n_by_n_tensor_for_a_swarm():
    n_agents, batch = 1024, 8
    critic = KNNCritic(N_OBS, N_ACT, n_agents, k=6)
    assert _largest_tensor_of_an_update(critic, n_agents, batch) < batch * n_agents**2


def test_knn_search_in_chunks_equals_the_search_in_one_piece(monkeypatch):
    critic = KNNCritic(N_OBS, N_ACT, n_agents=40, k=5)
    position = torch.randn(3, 2, 40, 3, generator=torch.Generator().manual_seed(0))
    one_piece = critic.neighbours(position)
    monkeypatch.setattr(critics, "_SEARCH_CHUNK_ELEMENTS", 7 * position.numel())  # 7 agents
    assert torch.equal(critic.neighbours(position), one_piece)


def test_knn_search_saves_nothing_for_backward():
    critic = KNNCritic(N_OBS, N_ACT, n_agents=10, k=3)
    position = torch.randn(4, 10, 2, requires_grad=True)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
        critic.neighbours(position)
    assert saved == []
