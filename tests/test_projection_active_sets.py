"""The active-set enumeration of the box QP agrees with the interior-point method.

Small working sets (the agents of one env step) are solved by trying every active set
(``solve_box_qp``'s fast path); larger ones by the interior-point method. Both must
give the same exact solution, including on degenerate problems.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_safe_marl.safety.projection import qp_projection
from torchrl_safe_marl.safety.qp import active_sets, solve_box_qp

TOL = 1e-5
PROPERTY = settings(max_examples=40, deadline=None)


pytestmark = pytest.mark.usefixtures("single_thread")


def interior_point(*args, **kwargs):
    """``qp_projection`` with the enumeration turned off (every problem to the IPM)."""
    budget = active_sets._ENUMERATION_BUDGET
    active_sets._ENUMERATION_BUDGET = 0
    try:
        return qp_projection(*args, **kwargs)
    finally:
        active_sets._ENUMERATION_BUDGET = budget


def random_problem(seed: int, batch: int, n_constraints: int, n_actions: int, feasible: bool):
    gen = torch.Generator().manual_seed(seed)
    scale = 0.05 + torch.rand(batch, n_constraints, 1, generator=gen, dtype=torch.float64)
    jacobian = (
        torch.randn(batch, n_constraints, n_actions, generator=gen, dtype=torch.float64) * scale
    )
    action = (torch.rand(batch, n_actions, generator=gen, dtype=torch.float64) * 2 - 1) * 1.5
    if feasible:
        inside = (torch.rand(batch, n_actions, generator=gen, dtype=torch.float64) * 2 - 1) * 0.9
        margin = torch.rand(batch, n_constraints, generator=gen, dtype=torch.float64) * 0.3
        constraint = -(jacobian * inside.unsqueeze(-2)).sum(-1) - margin
    else:
        constraint = torch.randn(batch, n_constraints, generator=gen, dtype=torch.float64) * 0.5
    return action, constraint, jacobian


def assert_same_solution(fast, slow):
    assert fast.iterations == 0  # solved without interior-point iterations
    assert (fast.residual <= TOL).all()
    torch.testing.assert_close(fast.action, slow.action, atol=1e-6, rtol=0)
    torch.testing.assert_close(fast.violation, slow.violation, atol=1e-6, rtol=0)


@PROPERTY
@given(
    seed=st.integers(0, 2**31 - 1),
    n_constraints=st.integers(1, 4),
    n_actions=st.integers(1, 3),
    soft=st.booleans(),
    feasible=st.booleans(),
)
def test_enumeration_agrees_with_the_interior_point_method(
    seed, n_constraints, n_actions, soft, feasible
):
    feasible = feasible or not soft  # a hard QP needs a feasible point
    action, constraint, jacobian = random_problem(seed, 4, n_constraints, n_actions, feasible)
    fast = qp_projection(action, constraint, jacobian, soft=soft, rho=20.0)
    slow = interior_point(action, constraint, jacobian, soft=soft, rho=20.0)
    assert_same_solution(fast, slow)


def test_all_inactive_rows_are_returned_unchanged():
    action = torch.rand(16, 2, dtype=torch.float64) * 2 - 1
    jacobian = torch.randn(16, 4, 2, dtype=torch.float64)
    constraint = -jacobian.abs().sum(-1) - 0.1
    out = qp_projection(action, constraint, jacobian, soft=True)
    assert torch.equal(out.action, action)
    assert out.iterations == 0


def test_all_constraints_active_at_a_vertex():
    # four half-planes, all violated at ã, meeting only at the origin's corner x ≤ 0.2, y ≤ 0.3
    action = torch.tensor([[0.9, 0.8]], dtype=torch.float64).expand(4, 2)
    jacobian = torch.tensor(
        [[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, 1.0]], dtype=torch.float64
    ).expand(4, 4, 2)
    constraint = -torch.tensor([0.2, 0.3, 0.5, 0.7], dtype=torch.float64).expand(4, 4)
    for soft in (False, True):
        fast = qp_projection(action, constraint, jacobian, soft=soft)
        slow = interior_point(action, constraint, jacobian, soft=soft)
        assert_same_solution(fast, slow)
        torch.testing.assert_close(
            fast.action, torch.tensor([[0.2, 0.3]], dtype=torch.float64).expand(4, 2)
        )


def test_duplicated_and_zero_constraints():
    # rows 0 and 1 are the same constraint; row 2 has g = 0 and holds; row 3 too
    action = torch.tensor([[1.0, 0.5], [-0.5, 1.0]], dtype=torch.float64)
    g = torch.tensor([1.0, 1.0], dtype=torch.float64)
    jacobian = torch.stack([g, g, torch.zeros(2, dtype=torch.float64), -g]).expand(2, 4, 2)
    constraint = torch.tensor([[-0.5, -0.5, -1.0, -3.0]], dtype=torch.float64).expand(2, 4)
    for soft in (False, True):
        fast = qp_projection(action, constraint, jacobian, soft=soft)
        slow = interior_point(action, constraint, jacobian, soft=soft)
        assert_same_solution(fast, slow)


def test_infeasible_rows_get_the_soft_slack():
    # g = 0 with c > 0, and two opposite half-planes that cannot both hold
    action = torch.tensor([[0.5, 0.5]], dtype=torch.float64).expand(3, 2)
    jacobian = torch.tensor(
        [[[0.0, 0.0], [1.0, 0.0]], [[1.0, 0.0], [-1.0, 0.0]], [[0.1, 0.0], [0.0, 0.1]]],
        dtype=torch.float64,
    )
    constraint = torch.tensor([[0.3, -0.1], [0.5, 0.5], [1.0, 1.0]], dtype=torch.float64)
    rho = 2.0
    fast = qp_projection(action, constraint, jacobian, soft=True, rho=rho)
    slow = interior_point(action, constraint, jacobian, soft=True, rho=rho)
    assert_same_solution(fast, slow)
    assert (fast.multipliers >= rho - 1e-9).any(-1).all()  # a slack in every row
    assert not fast.feasible.any()


@pytest.mark.parametrize("soft", [False, True])
def test_unbounded_coordinates(soft):
    action, constraint, jacobian = random_problem(5, 32, 3, 2, feasible=True)
    fast = qp_projection(action, constraint, jacobian, soft=soft, low=None, high=None)
    slow = interior_point(action, constraint, jacobian, soft=soft, low=None, high=None)
    assert_same_solution(fast, slow)
    fast = qp_projection(action, constraint, jacobian, soft=soft, low=-1.0, high=None)
    slow = interior_point(action, constraint, jacobian, soft=soft, low=-1.0, high=None)
    assert_same_solution(fast, slow)


def test_one_env_step_is_solved_without_iterations():
    # the layer's calls: 50 worlds × 3 agents, K = 4, A = 2, half the constraints active
    action, constraint, jacobian = random_problem(11, 150, 4, 2, feasible=True)
    assert (constraint + (jacobian * action.unsqueeze(-2)).sum(-1) > 0).any(-1).float().mean() > 0.5
    for soft in (False, True):
        out = qp_projection(action.float(), constraint.float(), jacobian.float(), soft=soft)
        assert out.iterations == 0
        assert (out.residual <= TOL).all()


def test_large_batches_use_the_interior_point_method_with_the_same_result():
    action, constraint, jacobian = random_problem(12, 3000, 4, 2, feasible=False)
    whole = qp_projection(action, constraint, jacobian, soft=True)
    assert whole.iterations > 0
    parts = [
        qp_projection(a, c, g, soft=True)
        for a, c, g in zip(action.split(50), constraint.split(50), jacobian.split(50), strict=True)
    ]
    torch.testing.assert_close(
        whole.action, torch.cat([p.action for p in parts]), atol=1e-6, rtol=0
    )


def test_solve_box_qp_enumeration_handles_never_binding_rows():
    # an infinite right-hand side never binds; the other row does
    reference = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    matrix = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
    offset = torch.tensor([[float("inf"), 0.5]], dtype=torch.float64)
    x, lam, residual, iterations = solve_box_qp(
        reference, matrix, offset, -torch.ones(1, 2), torch.ones(1, 2)
    )
    torch.testing.assert_close(x, torch.tensor([[1.0, 0.5]], dtype=torch.float64))
    torch.testing.assert_close(lam, torch.tensor([[0.0, 0.5]], dtype=torch.float64))
    assert iterations == 0 and residual.item() <= TOL


def test_a_violation_below_the_tolerance_is_still_projected_exactly():
    # c + gᵀã = 4e-6 > 0: below tol, but with ‖g‖ ≈ 0.1 the exact a* is 4e-5 away
    action = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    jacobian = torch.tensor([[[0.08, 0.05]]], dtype=torch.float64)
    constraint = -(jacobian * action.unsqueeze(-2)).sum(-1) + 4e-6
    out = qp_projection(action, constraint, jacobian)
    linear = constraint + (jacobian * out.action.unsqueeze(-2)).sum(-1)
    torch.testing.assert_close(linear, torch.zeros(1, 1, dtype=torch.float64), atol=1e-12, rtol=0)
    assert out.iterations == 0
