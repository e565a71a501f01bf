"""Specifications of the batched safety projections (torchrl_safe_marl.safety.projection)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from torchrl_safe_marl.safety.projection import (
    closed_form_projection,
    joint_constraint_matrix,
    joint_projection,
    qp_projection,
)

TOL = 1e-5
PROPERTY = settings(max_examples=40, deadline=None)


pytestmark = pytest.mark.usefixtures("single_thread")


# ----------------------------------------------------------------------------- problems


def feasible_problem(seed: int, batch: int, n_constraints: int, n_actions: int):
    """Random problems with a strictly feasible point inside the box [-1, 1]."""
    gen = torch.Generator().manual_seed(seed)
    scale = 0.05 + torch.rand(batch, n_constraints, 1, generator=gen, dtype=torch.float64)
    jacobian = (
        torch.randn(batch, n_constraints, n_actions, generator=gen, dtype=torch.float64) * scale
    )
    inside = (torch.rand(batch, n_actions, generator=gen, dtype=torch.float64) * 2 - 1) * 0.9
    margin = torch.rand(batch, n_constraints, generator=gen, dtype=torch.float64) * 0.3
    constraint = -(jacobian * inside.unsqueeze(-2)).sum(-1) - margin  # c + gᵀ inside = -margin
    action = (torch.rand(batch, n_actions, generator=gen, dtype=torch.float64) * 2 - 1) * 1.5
    return action, constraint, jacobian


def arbitrary_problem(seed: int, batch: int, n_constraints: int, n_actions: int):
    """Random problems, feasible or not."""
    gen = torch.Generator().manual_seed(seed)
    jacobian = (
        torch.randn(batch, n_constraints, n_actions, generator=gen, dtype=torch.float64) * 0.3
    )
    constraint = torch.randn(batch, n_constraints, generator=gen, dtype=torch.float64) * 0.5
    action = (torch.rand(batch, n_actions, generator=gen, dtype=torch.float64) * 2 - 1) * 1.5
    return action, constraint, jacobian


def pair_problem(seed: int, batch: int, n_agents: int, n_constraints: int, n_actions: int = 2):
    """Joint problems with pair constraints c + gᵀa_i − gᵀa_j ≤ 0, feasible at a point."""
    gen = torch.Generator().manual_seed(seed)
    jacobian = torch.randn(
        batch, n_agents, n_constraints, n_actions, generator=gen, dtype=torch.float64
    )
    jacobian = jacobian * 0.2
    offsets = torch.randint(1, n_agents, (batch, n_agents, n_constraints), generator=gen)
    partner = (torch.arange(n_agents).view(1, -1, 1) + offsets) % n_agents
    obstacle = torch.rand(batch, n_agents, n_constraints, generator=gen) < 0.25
    partner = torch.where(obstacle, torch.full_like(partner, -1), partner)
    inside = torch.rand(batch, n_agents, n_actions, generator=gen, dtype=torch.float64) * 2 - 1
    inside = inside * 0.9
    matrix = joint_constraint_matrix(jacobian, partner, -jacobian)
    value = (matrix @ inside.reshape(batch, -1, 1)).reshape(batch, n_agents, n_constraints)
    margin = torch.rand(batch, n_agents, n_constraints, generator=gen, dtype=torch.float64) * 0.2
    constraint = -value - margin
    action = torch.rand(batch, n_agents, n_actions, generator=gen, dtype=torch.float64) * 2 - 1
    return action, constraint, jacobian, partner


def enumerate_active_sets(action, constraint, jacobian, low=-1.0, high=1.0):
    """Exact projection of one small problem by trying every active set (A = 2)."""
    n_actions = action.shape[-1]
    eye = np.eye(n_actions)
    rows = np.concatenate([jacobian, eye, -eye])  # [K + 2A, A]
    bounds = np.concatenate([-constraint, np.full(n_actions, high), np.full(n_actions, -low)])
    best = None
    for size in range(n_actions + 1):
        for subset in itertools.combinations(range(len(rows)), size):
            sub = rows[list(subset)]
            if size and abs(np.linalg.det(sub @ sub.T)) < 1e-12:
                continue
            if size:
                nu = np.linalg.solve(sub @ sub.T, sub @ action - bounds[list(subset)])
                point = action - sub.T @ nu
                if (nu < -1e-10).any():
                    continue
            else:
                point = action.copy()
            if (rows @ point - bounds > 1e-9).any():
                continue
            cost = 0.5 * np.sum((point - action) ** 2)
            if best is None or cost < best[0]:
                best = (cost, point)
    return best[1]


def kkt_box_multipliers(action, safe, lam, jacobian):
    """Box multipliers μ from stationarity a* − ã + Σ λ_k g_k + μ = 0."""
    return action - (jacobian * lam.unsqueeze(-1)).sum(-2) - safe


# ------------------------------------------------------------------------- closed form


def test_closed_form_applies_dalal_multiplier_of_the_violated_constraint():
    action = torch.tensor([[0.5, 0.5]])
    constraint = torch.tensor([[0.1, -1.0]])
    jacobian = torch.tensor([[[0.2, 0.0], [0.0, 0.2]]])
    out = closed_form_projection(action, constraint, jacobian)
    lam = (0.2 * 0.5 + 0.1) / 0.04  # [(gᵀã + c − C)/(gᵀg)]⁺
    torch.testing.assert_close(out.multipliers, torch.tensor([[lam, 0.0]]))
    torch.testing.assert_close(out.action, torch.tensor([[0.5 - lam * 0.2, 0.5]]))
    assert out.feasible.all()


def test_closed_form_leaves_safe_action_unchanged():
    action = torch.tensor([[0.3, -0.2]])
    out = closed_form_projection(action, torch.tensor([[-1.0]]), torch.tensor([[[1.0, 1.0]]]))
    assert torch.equal(out.action, action)
    assert torch.equal(out.multipliers, torch.zeros(1, 1))


def test_closed_form_equals_exact_projection_with_one_constraint_and_no_box():
    action, constraint, jacobian = arbitrary_problem(0, 64, 1, 3)
    closed = closed_form_projection(action, constraint, jacobian)
    exact = qp_projection(action, constraint, jacobian, low=None, high=None)
    torch.testing.assert_close(closed.action, exact.action)
    torch.testing.assert_close(closed.multipliers, exact.multipliers)


def test_closed_form_ignores_constraints_with_zero_gradient():
    out = closed_form_projection(
        torch.tensor([[0.5, 0.5]]), torch.tensor([[1.0]]), torch.zeros(1, 1, 2)
    )
    assert torch.equal(out.action, torch.tensor([[0.5, 0.5]]))
    assert not out.feasible.item()


# --------------------------------------------------------------------------- exact QP


@PROPERTY
@given(
    seed=st.integers(0, 2**31 - 1),
    n_constraints=st.integers(1, 6),
    n_actions=st.integers(1, 5),
    soft=st.booleans(),
)
def test_projection_satisfies_all_linearized_constraints(seed, n_constraints, n_actions, soft):
    action, constraint, jacobian = feasible_problem(seed, 16, n_constraints, n_actions)
    out = qp_projection(action, constraint, jacobian, soft=soft, rho=1e4)
    linearized = constraint + (jacobian * out.action.unsqueeze(-2)).sum(-1)
    assert (linearized <= TOL).all()
    assert (out.action.abs() <= 1.0).all()
    assert out.feasible.all()
    assert (out.residual <= TOL).all()


@PROPERTY
@given(seed=st.integers(0, 2**31 - 1), n_constraints=st.integers(0, 5), soft=st.booleans())
def test_projection_without_active_constraint_returns_the_input(seed, n_constraints, soft):
    gen = torch.Generator().manual_seed(seed)
    action = torch.rand(8, 3, generator=gen) * 2 - 1
    jacobian = torch.randn(8, n_constraints, 3, generator=gen)
    constraint = -(jacobian.abs().sum(-1)) - 0.1  # c + gᵀa < 0 for every a in the box
    out = qp_projection(action, constraint, jacobian, soft=soft)
    assert torch.equal(out.action, action)
    assert torch.equal(out.multipliers, torch.zeros(8, n_constraints))
    assert out.iterations == 0


@PROPERTY
@given(
    seed=st.integers(0, 2**31 - 1),
    n_constraints=st.integers(1, 6),
    n_actions=st.integers(1, 4),
    soft=st.booleans(),
)
def test_projection_satisfies_the_kkt_conditions(seed, n_constraints, n_actions, soft):
    rho = 50.0
    make = arbitrary_problem if soft else feasible_problem
    action, constraint, jacobian = make(seed, 16, n_constraints, n_actions)
    out = qp_projection(action, constraint, jacobian, soft=soft, rho=rho)
    lam, safe = out.multipliers, out.action
    excess = constraint + (jacobian * safe.unsqueeze(-2)).sum(-1)  # c + gᵀa* − C
    assert (lam >= 0).all()
    if soft:
        assert (lam <= rho).all()
        # slack ε = [excess]⁺ with λ = ρ where ε > 0
        assert ((excess <= TOL) | (lam >= rho - 1e-6)).all()
    else:
        assert (excess <= TOL).all()
    # complementary slackness on the constraint (or, soft, on ε ≥ 0 via λ < ρ)
    assert ((lam * excess.clamp(max=0.0)).abs() <= 1e-4).all()
    # stationarity a* − ã + Σ λ g + μ = 0 with μ the box multipliers
    box = kkt_box_multipliers(action, safe, lam, jacobian)
    free = (safe > -1.0) & (safe < 1.0)
    assert (box[free].abs() <= 1e-9).all()
    assert (box[safe >= 1.0] >= -1e-9).all()
    assert (box[safe <= -1.0] <= 1e-9).all()


@PROPERTY
@given(seed=st.integers(0, 2**31 - 1), n_constraints=st.integers(1, 3))
def test_projection_matches_active_set_enumeration(seed, n_constraints):
    action, constraint, jacobian = feasible_problem(seed, 6, n_constraints, 2)
    out = qp_projection(action, constraint, jacobian)
    for i in range(action.shape[0]):
        expected = enumerate_active_sets(
            action[i].numpy(), constraint[i].numpy(), jacobian[i].numpy()
        )
        np.testing.assert_allclose(out.action[i].numpy(), expected, atol=1e-6)


@PROPERTY
@given(seed=st.integers(0, 2**31 - 1), n_constraints=st.integers(1, 6), rho=st.floats(0.1, 1e3))
@example(seed=0, n_constraints=5, rho=1.0)  # the box rows' start multiplier ρ − 1 was 0: NaN
def test_soft_projection_is_always_finite(seed, n_constraints, rho):
    gen = torch.Generator().manual_seed(seed)
    action = torch.randn(32, 2, generator=gen) * 3
    jacobian = torch.randn(32, n_constraints, 2, generator=gen) * torch.rand(1, generator=gen) * 2
    constraint = torch.randn(32, n_constraints, generator=gen) * 5
    out = qp_projection(action, constraint, jacobian, soft=True, rho=rho)
    assert torch.isfinite(out.action).all()
    assert torch.isfinite(out.multipliers).all()
    assert ((out.multipliers >= 0) & (out.multipliers <= rho)).all()
    assert (out.residual <= TOL).all()


def test_soft_projection_matches_slsqp_on_infeasible_problems():
    action, constraint, jacobian = arbitrary_problem(3, 12, 4, 2)
    rho = 5.0
    out = qp_projection(action, constraint, jacobian, soft=True, rho=rho)
    for i in range(action.shape[0]):
        a, c, g = action[i].numpy(), constraint[i].numpy(), jacobian[i].numpy()

        def cost(z, a=a):
            return 0.5 * np.sum((z[:2] - a) ** 2) + rho * z[2:].sum()

        cons = [
            {"type": "ineq", "fun": lambda z, c=c, g=g: z[2:] - (c + g @ z[:2])},
            {"type": "ineq", "fun": lambda z: z[2:]},
        ]
        start = np.concatenate([np.clip(a, -1, 1), np.ones(4)])
        ref = minimize(
            cost,
            start,
            constraints=cons,
            bounds=[(-1, 1)] * 2 + [(None, None)] * 4,
            method="SLSQP",
            options={"ftol": 1e-12, "maxiter": 500},
        )
        safe = out.action[i].numpy()
        ours = 0.5 * np.sum((safe - a) ** 2) + rho * np.maximum(c + g @ safe, 0).sum()
        assert ours <= ref.fun + 1e-6
        np.testing.assert_allclose(safe, ref.x[:2], atol=1e-4)


def test_soft_projection_equals_hard_projection_when_multipliers_stay_below_rho():
    action, constraint, jacobian = feasible_problem(7, 64, 3, 2)
    hard = qp_projection(action, constraint, jacobian)
    soft = qp_projection(
        action, constraint, jacobian, soft=True, rho=hard.multipliers.max().item() + 1
    )
    torch.testing.assert_close(soft.action, hard.action)


def test_hard_projection_reports_infeasible_problems():
    # c = 1 with ‖g‖ = 0.1: no action in the box reaches c + gᵀa ≤ 0
    out = qp_projection(torch.zeros(1, 2), torch.tensor([[1.0]]), torch.tensor([[[0.1, 0.0]]]))
    assert not out.feasible.item()
    assert torch.isfinite(out.action).all()
    torch.testing.assert_close(out.action, torch.tensor([[-1.0, 0.0]]))


def test_projection_respects_custom_action_box_and_thresholds():
    action = torch.tensor([[0.9, 0.9]])
    jacobian = torch.tensor([[[1.0, 0.0]]])
    out = qp_projection(action, torch.zeros(1, 1), jacobian, threshold=0.2, low=0.0, high=0.5)
    torch.testing.assert_close(out.action, torch.tensor([[0.2, 0.5]]))


def test_projection_supports_arbitrary_leading_dims():
    action, constraint, jacobian = feasible_problem(1, 24, 3, 2)
    out = qp_projection(
        action.view(2, 3, 4, 2), constraint.view(2, 3, 4, 3), jacobian.view(2, 3, 4, 3, 2)
    )
    flat = qp_projection(action, constraint, jacobian)
    assert out.action.shape == (2, 3, 4, 2)
    assert out.multipliers.shape == (2, 3, 4, 3)
    assert out.feasible.shape == (2, 3, 4)
    torch.testing.assert_close(out.action.reshape(24, 2), flat.action)


def test_projection_keeps_the_input_dtype():
    action, constraint, jacobian = feasible_problem(2, 8, 2, 2)
    out = qp_projection(action.float(), constraint.float(), jacobian.float())
    assert out.action.dtype == torch.float32
    assert out.multipliers.dtype == torch.float32
    assert (out.violation <= TOL).all()


def test_projection_passes_gradients_to_the_input_action():
    action, constraint, jacobian = feasible_problem(4, 8, 2, 2)
    action = action.clamp(-0.5, 0.5).requires_grad_(True)
    qp_projection(action, constraint, jacobian).action.sum().backward()
    assert action.grad is not None
    assert torch.isfinite(action.grad).all()


@pytest.mark.parametrize("name", ["action", "constraint", "jacobian", "threshold"])
def test_projection_rejects_nan_naming_the_tensor(name):
    inputs = {
        "action": torch.zeros(2, 2),
        "constraint": torch.zeros(2, 3),
        "jacobian": torch.ones(2, 3, 2),
        "threshold": torch.zeros(2, 3),
    }
    inputs[name] = inputs[name].clone()
    inputs[name].view(-1)[0] = float("nan")
    for solve in (qp_projection, closed_form_projection):
        with pytest.raises(ValueError, match=name):
            solve(**inputs)


def test_projection_rejects_mismatched_shapes_naming_the_expected_ones():
    with pytest.raises(ValueError, match=r"jacobian \[\*, K, A\]"):
        qp_projection(torch.zeros(4, 2), torch.zeros(4, 3), torch.zeros(4, 2, 2))
    with pytest.raises(ValueError, match=r"expected jacobian \(4, 3, 2\)"):
        closed_form_projection(torch.zeros(4, 2), torch.zeros(4, 3), torch.zeros(4, 3, 3))
    with pytest.raises(ValueError, match="low"):
        qp_projection(
            torch.zeros(4, 2), torch.zeros(4, 1), torch.zeros(4, 1, 2), low=torch.zeros(3)
        )


# ------------------------------------------------------------------------------- joint


def test_joint_constraint_matrix_places_own_and_partner_blocks():
    jacobian = torch.arange(1.0, 7.0).view(1, 3, 1, 2)  # agents 0, 1, 2 with one constraint each
    partner = torch.tensor([[[2], [-1], [0]]])
    matrix = joint_constraint_matrix(jacobian, partner, -jacobian)
    expected = torch.tensor(
        [
            [1.0, 2.0, 0.0, 0.0, -1.0, -2.0],
            [0.0, 0.0, 3.0, 4.0, 0.0, 0.0],
            [-5.0, -6.0, 0.0, 0.0, 5.0, 6.0],
        ]
    )
    assert torch.equal(matrix[0], expected)


@pytest.mark.parametrize("n_agents", [2, 3, 5, 10])
def test_joint_projection_matches_slsqp_for_any_number_of_agents(n_agents):
    n_constraints = min(3, n_agents - 1)
    action, constraint, jacobian, partner = pair_problem(n_agents, 3, n_agents, n_constraints)
    out = joint_projection(action, constraint, jacobian, partner)
    assert out.multipliers.shape == (3, n_agents, n_constraints)
    for b in range(3):
        matrix = joint_constraint_matrix(
            jacobian[b : b + 1], partner[b : b + 1], -jacobian[b : b + 1]
        )
        rows, offset = matrix[0].numpy(), -constraint[b].reshape(-1).numpy()
        target = action[b].reshape(-1).numpy()
        ref = minimize(
            lambda x, t=target: 0.5 * np.sum((x - t) ** 2),
            np.clip(target, -1, 1),
            jac=lambda x, t=target: x - t,
            constraints=[{"type": "ineq", "fun": lambda x, r=rows, h=offset: h - r @ x}],
            bounds=[(-1, 1)] * target.size,
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 1000},
        )
        np.testing.assert_allclose(out.action[b].reshape(-1).numpy(), ref.x, atol=1e-5)
    assert out.feasible.all()


@pytest.mark.parametrize("n_agents", [2, 3, 5, 10])
def test_joint_projection_satisfies_every_pair_constraint(n_agents):
    action, constraint, jacobian, partner = pair_problem(100 + n_agents, 32, n_agents, n_agents - 1)
    out = joint_projection(action, constraint, jacobian, partner, soft=True, rho=1e4)
    partner_action = torch.where(
        (partner >= 0).unsqueeze(-1),
        out.action.gather(1, partner.clamp_min(0).flatten(1).unsqueeze(-1).expand(-1, -1, 2)).view(
            *partner.shape, 2
        ),
        torch.zeros(1, dtype=action.dtype),
    )
    value = constraint + (jacobian * (out.action.unsqueeze(-2) - partner_action)).sum(-1)
    assert (value <= TOL).all()
    assert (out.action.abs() <= 1.0).all()


def test_joint_projection_shares_a_pair_correction_between_the_two_agents():
    # two agents heading at each other along x; c + g (a_0 − a_1) ≤ 0, seen by both
    action = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]])
    jacobian = torch.tensor([[[[0.2, 0.0]], [[-0.2, 0.0]]]])
    partner = torch.tensor([[[1], [0]]])
    constraint = torch.tensor([[[0.0], [0.0]]])
    joint = joint_projection(action, constraint, jacobian, partner)
    torch.testing.assert_close(joint.action, torch.zeros(1, 2, 2))
    # each agent alone makes all of the correction
    alone = qp_projection(action[0], constraint[0] + 0.2, jacobian[0])
    torch.testing.assert_close(alone.action, torch.tensor([[-1.0, 0.0], [1.0, 0.0]]))


def test_joint_projection_without_partners_equals_per_agent_projection():
    action, constraint, jacobian = feasible_problem(5, 32, 3, 2)
    action, constraint, jacobian = (
        action.view(8, 4, 2),
        constraint.view(8, 4, 3),
        jacobian.view(8, 4, 3, 2),
    )
    no_partner = torch.full((8, 4, 3), -1)
    joint = joint_projection(action, constraint, jacobian, no_partner)
    each = qp_projection(action, constraint, jacobian)
    torch.testing.assert_close(joint.action, each.action, atol=1e-6, rtol=0)


def test_joint_projection_uses_a_given_partner_jacobian():
    action = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    jacobian = torch.tensor([[[[1.0, 0.0]], [[0.0, 0.0]]]])
    partner = torch.tensor([[[1], [-1]]])
    constraint = torch.tensor([[[-0.5], [-1.0]]])
    # with zero partner gradient only agent 0 can correct: a_0 ≤ 0.5
    out = joint_projection(action, constraint, jacobian, partner, torch.zeros_like(jacobian))
    torch.testing.assert_close(out.action, torch.tensor([[[0.5, 0.0], [0.0, 0.0]]]))


def test_joint_projection_rejects_bad_partners():
    action, constraint, jacobian = (
        torch.zeros(1, 3, 2),
        torch.zeros(1, 3, 1),
        torch.ones(1, 3, 1, 2),
    )
    with pytest.raises(ValueError, match="partner indices"):
        joint_projection(action, constraint, jacobian, torch.full((1, 3, 1), 3))
    with pytest.raises(ValueError, match="itself"):
        joint_projection(action, constraint, jacobian, torch.tensor([[[0], [2], [1]]]))
    with pytest.raises(ValueError, match=r"\[\*, N, K\]"):
        joint_projection(action, constraint, jacobian, torch.zeros(1, 3, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="partner_jacobian"):
        joint_projection(
            action,
            constraint,
            jacobian,
            torch.full((1, 3, 1), -1),
            torch.full_like(jacobian, float("nan")),
        )
