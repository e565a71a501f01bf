"""Specifications of SafetyLayer (policy placement) and SafetyTransform (env placement)."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import AdditiveGaussianModule

from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.safety import (
    SOLVERS,
    AnalyticConstraintModel,
    LearnedConstraintModel,
    SafetyLayer,
    SafetyTransform,
)

SOFT_TOL = 1e-4


pytestmark = pytest.mark.usefixtures("single_thread")


def navigation(num_envs: int = 8, n_agents: int = 3, seed: int = 0) -> ParticleEnv:
    return ParticleEnv("navigation", num_envs=num_envs, n_agents=n_agents, seed=seed)


def linearized(td, action_key=("agents", "action")):
    """``c + gᵀa`` of the stored action, with the env's own jacobian, ``[*, N, K]``."""
    jac = td["agents", "constraint_jacobian"]
    return td["agents", "constraint"] + (jac * td[action_key].unsqueeze(-2)).sum(-1)


def crowded_td(n_agents: int = 3, n_constraints: int = 2, num_envs: int = 16, seed: int = 0):
    """A tensordict whose constraints are active for random actions, feasible at a point.

    Each constraint of agent ``i`` couples it to a partner ``j`` (``-1`` when ``N = 1``)
    with the pair-distance structure ``c + gᵀ(a_i − a_j)``, feasible at ``a = 0``.
    """
    gen = torch.Generator().manual_seed(seed)
    jac = torch.randn(num_envs, n_agents, n_constraints, 2, generator=gen) * 0.2
    action = torch.rand(num_envs, n_agents, 2, generator=gen) * 2 - 1
    constraint = -torch.rand(num_envs, n_agents, n_constraints, generator=gen) * 0.05
    own = torch.arange(n_agents).view(1, -1, 1)
    partner = (own + 1 + torch.arange(n_constraints)) % n_agents
    partner = torch.where(partner == own, torch.full_like(partner, -1), partner)
    return TensorDict(
        {
            ("agents", "action"): action,
            ("agents", "constraint"): constraint,
            ("agents", "constraint_jacobian"): jac,
            ("agents", "constraint_partner"): partner.expand(num_envs, -1, -1).clone(),
            ("agents", "observation"): torch.randn(num_envs, n_agents, 6, generator=gen),
        },
        [num_envs],
    )


# ------------------------------------------------------------------------------ layer


def test_layer_rejects_an_unknown_solver_listing_the_known_ones():
    with pytest.raises(ValueError, match="closed_form, qp, joint"):
        SafetyLayer(AnalyticConstraintModel(), solver="dykstra")
    assert SOLVERS == ("closed_form", "qp", "joint")


@pytest.mark.parametrize("solver", SOLVERS)
def test_layer_writes_the_safe_action_and_keeps_the_raw_one(solver):
    td = crowded_td()
    raw = td["agents", "action"].clone()
    out = SafetyLayer(AnalyticConstraintModel(), solver=solver, soft=False)(td)
    assert torch.equal(out["next", "agents", "safety", "action_raw"], raw)
    assert out["next", "agents", "safety", "lambda"].shape == (16, 3, 2)
    assert out["next", "agents", "safety", "intervened"].shape == (16, 3, 1)
    assert out["next", "agents", "safety", "intervened"].dtype == torch.bool
    assert out["next", "agents", "safety", "correction"].shape == (16, 3, 1)
    assert out["next", "agents", "safety", "intervened"].any()
    if solver == "qp":  # each agent's own linearized constraints hold
        assert (linearized(out) <= 1e-5).all()
    if solver == "joint":  # the pair constraints hold for the joint action
        assert (out["next", "agents", "safety", "violation"] <= 1e-5).all()
    assert (out["agents", "action"].abs() <= 1.0).all()


def test_layer_leaves_safe_actions_unchanged():
    td = crowded_td()
    td["agents", "constraint"] = td["agents", "constraint"] - 10.0
    raw = td["agents", "action"].clone()
    out = SafetyLayer(AnalyticConstraintModel())(td)
    assert torch.equal(out["agents", "action"], raw)
    assert not out["next", "agents", "safety", "intervened"].any()
    assert torch.equal(out["next", "agents", "safety", "lambda"], torch.zeros(16, 3, 2))


@pytest.mark.parametrize(("n_agents", "n_constraints"), [(1, 1), (2, 1), (5, 4), (10, 9)])
@pytest.mark.parametrize("solver", SOLVERS)
def test_layer_works_for_any_number_of_agents_and_constraints(n_agents, n_constraints, solver):
    td = crowded_td(n_agents, n_constraints, num_envs=4)
    out = SafetyLayer(AnalyticConstraintModel(), solver=solver)(td)
    assert out["agents", "action"].shape == (4, n_agents, 2)
    assert out["next", "agents", "safety", "lambda"].shape == (4, n_agents, n_constraints)
    assert torch.isfinite(out["agents", "action"]).all()


def test_closed_form_and_qp_layers_agree_with_one_interior_constraint():
    td = TensorDict(
        {
            ("agents", "action"): torch.tensor([[[0.5, 0.2]]]),
            ("agents", "constraint"): torch.tensor([[[0.05]]]),
            ("agents", "constraint_jacobian"): torch.tensor([[[[0.2, 0.1]]]]),
        },
        [1],
    )
    closed = SafetyLayer(solver="closed_form")(td.clone())
    exact = SafetyLayer(solver="qp")(td.clone())
    torch.testing.assert_close(closed["agents", "action"], exact["agents", "action"])
    torch.testing.assert_close(
        closed["next", "agents", "safety", "lambda"], exact["next", "agents", "safety", "lambda"]
    )


def test_layer_thresholds_and_margin_tighten_the_constraints():
    td = TensorDict(
        {
            ("agents", "action"): torch.tensor([[[1.0, 0.0]]]),
            ("agents", "constraint"): torch.tensor([[[0.0]]]),
            ("agents", "constraint_jacobian"): torch.tensor([[[[1.0, 0.0]]]]),
        },
        [1],
    )
    out = SafetyLayer(thresholds=[0.5], margin=0.2, soft=False)(td)
    torch.testing.assert_close(out["agents", "action"], torch.tensor([[[0.3, 0.0]]]))


def test_layer_reads_the_action_box_from_the_action_spec():
    env = ParticleEnv("navigation", num_envs=2, n_agents=2, seed=0)
    layer = SafetyLayer(
        AnalyticConstraintModel(), action_spec=env.full_action_spec["agents", "action"]
    )
    assert torch.equal(layer.low, -torch.ones(2))
    assert torch.equal(layer.high, torch.ones(2))


def test_joint_layer_reads_the_partner_key():
    td = TensorDict(
        {
            ("agents", "action"): torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]]),
            ("agents", "constraint"): torch.zeros(1, 2, 1),
            ("agents", "constraint_jacobian"): torch.tensor([[[[0.2, 0.0]], [[-0.2, 0.0]]]]),
            ("agents", "constraint_partner"): torch.tensor([[[1], [0]]]),
        },
        [1],
    )
    joint = SafetyLayer(solver="joint", soft=False)(td.clone())
    alone = SafetyLayer(solver="qp", soft=False)(td.clone())
    torch.testing.assert_close(joint["agents", "action"], torch.zeros(1, 2, 2))  # half each
    torch.testing.assert_close(alone["agents", "action"], torch.zeros(1, 2, 2))  # c + ga ≤ 0 alone
    td["agents", "constraint"] = torch.full((1, 2, 1), 0.2)
    joint = SafetyLayer(solver="joint", soft=False)(td.clone())
    torch.testing.assert_close(joint["agents", "action"], torch.tensor([[[-0.5, 0.0], [0.5, 0.0]]]))


def test_layer_with_a_learned_model_reads_the_observation():
    td = crowded_td()
    model = LearnedConstraintModel(6, 2, 2)
    layer = SafetyLayer(model)
    assert ("agents", "observation") in layer.in_keys
    out = layer(td)
    assert out["agents", "constraint_jacobian"].shape == (16, 3, 2, 2)
    jacobian = out["agents", "constraint_jacobian"]
    value = td["agents", "constraint"] + (jacobian * out["agents", "action"].unsqueeze(-2)).sum(-1)
    assert (value[out["next", "agents", "safety", "violation"].squeeze(-1) == 0] <= 1e-4).all()


def test_layer_uses_the_group_name_for_its_keys():
    layer = SafetyLayer(AnalyticConstraintModel(group="agent"), group="agent")
    assert layer.action_key == ("agent", "action")
    assert layer.constraint_key == ("agent", "constraint")
    assert layer.jacobian_key == ("agent", "constraint_jacobian")
    assert ("agent", "constraint_jacobian") in layer.in_keys


def test_layer_after_exploration_makes_exploration_safe():
    env = navigation()
    policy = noisy_safe_policy(env, margin=0.1)
    torch.manual_seed(0)
    rollout = env.rollout(25, policy, break_when_any_done=False)
    stored = rollout["agents", "action"]
    # the stored action is the corrected one, the noisy one is kept as action_raw
    assert not torch.equal(stored, rollout["next", "agents", "safety", "action_raw"])
    assert (
        (linearized(rollout) <= -0.1 + SOFT_TOL)
        .logical_or(rollout["next", "agents", "safety", "violation"] > 0)
        .all()
    )


def noisy_safe_policy(env: ParticleEnv, **layer_kwargs) -> TensorDictSequential:
    """A linear actor, unit Gaussian noise and the layer, in that order."""
    spec = env.full_action_spec["agents", "action"]
    actor = TensorDictModule(
        nn.Sequential(
            nn.Linear(env.observation_spec["agents", "observation"].shape[-1], 2), nn.Tanh()
        ),
        in_keys=[("agents", "observation")],
        out_keys=[("agents", "action")],
    )
    noise = AdditiveGaussianModule(
        spec, sigma_init=1.0, sigma_end=1.0, annealing_num_steps=1, action_key=("agents", "action")
    )
    layer = SafetyLayer(AnalyticConstraintModel(), action_spec=spec, **layer_kwargs)
    return TensorDictSequential(actor, noise, layer)


def test_layer_in_a_collectors_policy_reports_where_the_transform_does():
    env = navigation()
    torch.manual_seed(0)
    policy = noisy_safe_policy(env, margin=0.1)
    collector = Collector(env, policy, frames_per_batch=80, auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    transform_keys = safe_navigation().rollout(2)["next", "agents", "safety"].keys()
    assert set(batch["next", "agents", "safety"].keys()) == set(transform_keys)
    proposal = batch["next", "agents", "safety", "action_raw"]
    moved = (batch["agents", "action"] != proposal).any(-1, keepdim=True)
    assert moved.any()
    assert torch.equal(moved, batch["next", "agents", "safety", "intervened"])


# -------------------------------------------------------------------------- transform


def safe_navigation(record: bool = True, **layer_kwargs) -> TransformedEnv:
    layer = SafetyLayer(AnalyticConstraintModel(), **layer_kwargs)
    return TransformedEnv(navigation(), SafetyTransform(layer, record_executed_action=record))


def test_transform_passes_torchrl_spec_checks():
    check_env_specs(safe_navigation(margin=0.05))


def test_transform_rollout_stores_the_executed_action():
    env = safe_navigation(margin=0.1)
    executed = []
    base_step = env.base_env._step

    def recording_step(tensordict):
        executed.append(tensordict["agents", "action"].clone())
        return base_step(tensordict)

    env.base_env._step = recording_step
    torch.manual_seed(0)
    rollout = env.rollout(25, break_when_any_done=False)
    assert torch.equal(rollout["agents", "action"], torch.stack(executed, 1))
    policy_action = rollout["next", "agents", "safety", "action_raw"]
    intervened = rollout["next", "agents", "safety", "intervened"].squeeze(-1)
    assert intervened.any()
    assert not torch.equal(rollout["agents", "action"][intervened], policy_action[intervened])
    assert torch.equal(rollout["agents", "action"][~intervened], policy_action[~intervened])


def test_transform_without_recording_leaves_the_policy_action_in_the_rollout():
    env = safe_navigation(record=False, margin=0.1)
    torch.manual_seed(0)
    rollout = env.rollout(25, break_when_any_done=False)
    assert torch.equal(
        rollout["agents", "action"], rollout["next", "agents", "safety", "action_raw"]
    )


def test_transform_collector_and_replay_buffer_store_the_executed_action():
    env = safe_navigation(margin=0.1)
    torch.manual_seed(0)
    collector = Collector(
        env, None, frames_per_batch=200, total_frames=200, auto_register_policy_transforms=False
    )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    for data in collector:
        buffer.extend(data.reshape(-1))
    collector.shutdown()
    sample = buffer.sample()
    # what is stored satisfies the linearized constraints (with the layer's margin)
    margin_ok = linearized(sample) <= -0.1 + SOFT_TOL
    assert (margin_ok | (sample["next", "agents", "safety", "lambda"] > 0)).all()
    changed = (sample["agents", "action"] != sample["next", "agents", "safety", "action_raw"]).any(
        -1
    )
    assert torch.equal(changed.unsqueeze(-1), sample["next", "agents", "safety", "intervened"])


def test_transform_reports_zeros_after_reset():
    env = safe_navigation()
    td = env.reset()
    assert torch.equal(td["agents", "safety", "lambda"], torch.zeros(8, 3, 2))
    assert not td["agents", "safety", "intervened"].any()


def test_transform_reduces_collisions_in_the_particle_world():
    def collisions(env):
        torch.manual_seed(0)
        env.set_seed(0)
        rollout = env.rollout(100, break_when_any_done=False)
        return rollout["next", "agents", "info", "collisions"].sum().item()

    plain = collisions(navigation(n_agents=5))
    layer = SafetyLayer(AnalyticConstraintModel(), margin=0.05)
    safe = collisions(TransformedEnv(navigation(n_agents=5), SafetyTransform(layer)))
    assert plain > 0
    assert safe < 0.5 * plain


# ---------------------------------------------------------------------- mpe2 reuse

STOPPING = 0.1 / 0.25  # mpe2 dt / damping: q = p + v·dt/damping


def spread_constraints(td, margin: float = 0.1):
    """Stopping-point collision constraints of mpe2 simple_spread from its observations.

    Observation of agent i: [v_i, p_i, landmarks (2N), other agents (2(N−1)), comm]. One
    step changes q by dt²/(m·d)·F = 0.04·5·(a₂ − a₁, a₄ − a₃) (core.py integrate_state,
    simple_env.py's sensitivity 5), so for c = 0.3 + margin − ‖q_i − q_j‖
    ∂c/∂a_i = 0.2·(0, u_x, −u_x, u_y, −u_y) with u = (q_i − q_j)/‖q_i − q_j‖.
    """
    obs = td["agent", "observation"]  # [*, N, O]
    q = obs[..., 2:4] + STOPPING * obs[..., 0:2]  # [*, N, 2]
    n_agents = q.shape[-2]
    others = torch.tensor([[j for j in range(n_agents) if j != i] for i in range(n_agents)])
    delta = q.unsqueeze(-2) - q[..., others, :]  # [*, N, N−1, 2]
    dist = delta.norm(dim=-1).clamp_min(1e-6)
    unit = delta / dist.unsqueeze(-1)
    jacobian = torch.zeros(*dist.shape, 5)
    jacobian[..., 1], jacobian[..., 2] = 0.2 * unit[..., 0], -0.2 * unit[..., 0]
    jacobian[..., 3], jacobian[..., 4] = 0.2 * unit[..., 1], -0.2 * unit[..., 1]
    return 0.3 + margin - dist, jacobian, others.expand(*dist.shape)


def spread_collisions(rollout) -> int:
    pos = rollout["next", "agent", "observation"][..., 2:4]  # [T, N, 2]
    dist = (pos.unsqueeze(-2) - pos.unsqueeze(-3)).norm(dim=-1)
    close = (dist < 0.3) & ~torch.eye(pos.shape[-2], dtype=torch.bool)
    return int(close.sum().item()) // 2


@pytest.mark.parametrize("solver", ["qp", "joint"])
def test_transform_makes_mpe_simple_spread_collide_less(solver):
    simple_spread_v4 = pytest.importorskip("mpe2.simple_spread_v4")
    from torchrl.envs import PettingZooWrapper

    def make(safe: bool):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = PettingZooWrapper(
                env=simple_spread_v4.parallel_env(N=3, continuous_actions=True, max_cycles=25)
            )
        if not safe:
            return env
        layer = SafetyLayer(
            group="agent", action_spec=env.full_action_spec["agent", "action"], solver=solver
        )
        return TransformedEnv(env, SafetyTransform(layer, constraint_fn=spread_constraints))

    def collisions(env) -> int:
        total = 0
        for seed in range(12):  # 300 steps
            env.set_seed(seed)
            torch.manual_seed(seed)
            total += spread_collisions(env.rollout(25, break_when_any_done=False))
        return total

    plain, safe = collisions(make(False)), collisions(make(True))
    assert plain >= 8
    assert safe <= 0.25 * plain


def test_transform_refuses_a_layer_reporting_outside_next():
    layer = SafetyLayer(AnalyticConstraintModel(), safety_key=("agents", "safety"))
    with pytest.raises(ValueError, match=r"safety_key \('agents', 'safety'\) is not under 'next'"):
        SafetyTransform(layer)
