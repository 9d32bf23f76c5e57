"""The load-distribution QP: objectives met when no limit binds, no squeeze under rigid-body motion,
strict priorities when limits bind, KKT residuals, and ProxSuite and OSQP agreeing."""

import numpy as np
import pytest

from models.grasp import grasp_matrix, internal_map, squeeze_directions
from service.coordination.distributor import LoadDistributor
from service.wire.messages import ArmState
from solvers.backends import ProxSuiteBackend, available_backends, make_backend
from solvers.distribution import DistributionData, solve_distribution
from solvers.errors import BackendError
from solvers.priority import Priority
from solvers.problem import QPProblem, kkt_residuals

POINTS = np.array([[-0.065, 0.0, 0.42], [0.065, 0.0, 0.42]])
CENTER = np.array([0.0, 0.0, 0.42])
BACKEND_NAMES = available_backends()  # every backend installed here: the loop's two, qpsolvers', CasADi's

# Backends that report failure on a strict mode's second stage when the objectives conflict: a finding for
# the benchmark, kept visible here as xfail.
DEGENERATE_FAILS = {
    "casadi:highs": "HiGHS reports failure on internal_first's second stage of the conflict problem",
}
CONFLICT_BACKENDS = [
    pytest.param(b, marks=pytest.mark.xfail(reason=DEGENERATE_FAILS[b], strict=False)) if b in DEGENERATE_FAILS else b
    for b in BACKEND_NAMES
]


def _states(points=POINTS, headroom=500.0):
    out = []
    for p in points:
        pose = np.eye(4)
        pose[:3, 3] = p
        out.append(ArmState(pose, np.zeros(6), np.zeros(6), np.eye(6), -headroom * np.ones(6), headroom * np.ones(6)))
    return out


def _distributor(backend="proxsuite", capacities=(3.0, 6.0), fast=True):
    return LoadDistributor(list(capacities), make_backend(backend), allow_fast_path=fast)


def _internal(x):
    e = squeeze_directions(POINTS)[0]
    internal = internal_map(2) @ x.ravel()
    return np.r_[internal[:3] @ e, internal[3:6]]


@pytest.mark.parametrize("backend", CONFLICT_BACKENDS)
@pytest.mark.parametrize("fast", [True, False])
def test_objectives_met_when_no_limit_binds(backend, fast):
    dist = _distributor(backend, fast=fast)
    wrench = np.array([0.5, -1.0, 13.0, 0.02, -0.01, 0.03])
    target = np.array([10.0, 0.0, 0.0, 0.0])
    for priority in (Priority.HIC_FIRST, Priority.INTERNAL_FIRST, Priority.WEIGHTED):
        x, result, fallback = dist.distribute(_states(), CENTER, wrench, target, priority)
        assert not fallback and result.ok
        np.testing.assert_allclose(grasp_matrix(POINTS, CENTER) @ x.ravel(), wrench, atol=1e-4)
        np.testing.assert_allclose(_internal(x), target, atol=1e-4)


def test_rigid_body_motion_squeezes_nothing_and_load_follows_capacity():
    dist = _distributor()
    # the box accelerating along every axis: no internal force commanded
    for accel in np.eye(3):
        wrench = np.r_[1.3 * accel + [0, 0, 1.3 * 9.81], 0, 0, 0]
        x, result, _ = dist.distribute(_states(), CENTER, wrench, np.zeros(4), Priority.HIC_FIRST)
        np.testing.assert_allclose(_internal(x), 0.0, atol=1e-9)
    # the shear left free goes by the regulariser: the UP6 (6 kg) lifts 1.61 times what the SV3X (3 kg) does, not
    # twice, since unequal lifts at symmetric grasps cost grasp torques, which it weighs too (the docs say 1.61)
    x, _, _ = dist.distribute(_states(), CENTER, np.r_[0, 0, 12.753, 0, 0, 0], np.zeros(4), Priority.HIC_FIRST)
    assert x[:, 2].sum() == pytest.approx(12.753)
    assert x[1, 2] / x[0, 2] == pytest.approx(1.612, abs=1e-3)
    equal = _distributor(capacities=(3.0, 3.0))
    x_equal, _, _ = equal.distribute(_states(), CENTER, np.r_[0, 0, 12.753, 0, 0, 0], np.zeros(4), Priority.HIC_FIRST)
    assert x_equal[0, 2] == pytest.approx(x_equal[1, 2])


def conflict_problem(priority):
    """Neither objective attainable, and each taking what the other needs.

    Capacity boxes of 1 kg (9.81 N a force axis) and a torque headroom that
    couples lift and squeeze (|f_x| + f_z <= 10 N per arm): a 25 N lift and a
    30 N squeeze are each out of reach, and lifting leaves no room to squeeze.
    """
    coupling = np.eye(6)
    coupling[0] = [1, 0, 1, 0, 0, 0]
    coupling[2] = [-1, 0, 1, 0, 0, 0]
    states = [ArmState(s.pose, s.twist, s.wrench, coupling, np.full(6, -500.0), np.r_[10.0, 500, 10.0, 500, 500, 500])
              for s in _states()]
    dist = LoadDistributor([1.0, 1.0], ProxSuiteBackend())
    c, lo, hi = dist.limits(states)
    return DistributionData(W=grasp_matrix(POINTS, CENTER), wrench_target=np.r_[0, 0, 25.0, 0, 0, 0],
                            A_int=dist.internal_rows(POINTS), internal_target=np.r_[30.0, 0, 0, 0],
                            A_free=dist.free_rows(POINTS), Q=dist.Q,
                            C=c, lower=lo, u=hi, priority=priority)


def _alone_residual(rows, target, data, backend):
    """The smallest |rows x - target| within the limits: that objective solved by itself."""
    n = rows.shape[1]
    problem = QPProblem(rows.T @ rows + 1e-6 * np.eye(n), -rows.T @ target, np.zeros((0, n)), np.zeros(0),
                        data.C, data.lower, data.u, name="alone")
    sol = make_backend(backend).solve(problem)
    assert sol.ok
    return float(np.linalg.norm(rows @ sol.x - target))


@pytest.mark.parametrize("backend", CONFLICT_BACKENDS)
def test_strict_priority_keeps_the_higher_objective_as_if_alone(backend):
    for priority, higher in ((Priority.HIC_FIRST, "hic"), (Priority.INTERNAL_FIRST, "internal")):
        data = conflict_problem(priority)
        both = solve_distribution(data, make_backend(backend))
        assert both.ok and not both.fast_path
        rows, target = (data.W, data.wrench_target) if higher == "hic" else (data.A_int, data.internal_target)
        res_alone = _alone_residual(rows, target, data, backend)
        res_both = both.hic_residual if higher == "hic" else both.internal_residual
        assert res_alone > 1.0  # the problem really conflicts
        assert res_both == pytest.approx(res_alone, abs=1e-3)
        # and the lower objective does worse than when it comes first
        swapped = Priority.INTERNAL_FIRST if priority == Priority.HIC_FIRST else Priority.HIC_FIRST
        other = solve_distribution(conflict_problem(swapped), make_backend(backend))
        lower_here = both.internal_residual if higher == "hic" else both.hic_residual
        lower_there = other.internal_residual if higher == "hic" else other.hic_residual
        assert lower_here > lower_there + 1.0


@pytest.mark.parametrize("priority", [Priority.HIC_FIRST, Priority.INTERNAL_FIRST, Priority.WEIGHTED])
@pytest.mark.parametrize("backend", CONFLICT_BACKENDS)
def test_kkt_residuals_and_backends_agree(priority, backend):
    data = conflict_problem(priority)
    reference = solve_distribution(data, make_backend("proxsuite", "high"))
    result = solve_distribution(data, make_backend(backend))
    assert result.ok, result.status
    for residuals in result.kkt():
        assert residuals["primal"] < 1e-6 and residuals["dual"] < 1e-5, residuals
    np.testing.assert_allclose(result.x, reference.x, atol=2e-3)


def test_switched_is_never_solved_at():
    """switched is the coordinator's choice between hic_first and internal_first: the QP refuses it."""
    with pytest.raises(ValueError, match="priority must be one of hic_first, internal_first, weighted, got 'switched'"):
        solve_distribution(conflict_problem(Priority.SWITCHED), ProxSuiteBackend(), allow_fast_path=False)


def test_infeasible_problem_falls_back_flagged_counted_and_finite():
    dist = _distributor()
    states = _states()
    x_good, _, _ = dist.distribute(states, CENTER, np.r_[0, 0, 12.75, 0, 0, 0], np.r_[10.0, 0, 0, 0],
                                   Priority.HIC_FIRST)
    # an arm whose torque headroom excludes zero: no wrench satisfies it
    bad = [ArmState(s.pose, s.twist, s.wrench, s.torque_map, np.full(6, 5.0), np.full(6, -5.0)) for s in states]
    x, result, fallback = dist.distribute(bad, CENTER, np.r_[0, 0, 12.75, 0, 0, 0], np.r_[10.0, 0, 0, 0],
                                          Priority.HIC_FIRST)
    assert fallback and dist.counters.fallbacks == 1 and dist.counters.failures == 1
    np.testing.assert_allclose(x, x_good)  # the last good answer, within its hold time
    assert np.all(np.isfinite(x))


def test_unknown_backend_is_refused():
    with pytest.raises(BackendError, match="unknown QP backend 'cplex'"):
        make_backend("cplex")


def test_kkt_residuals_detect_a_wrong_answer():
    data = conflict_problem(Priority.HIC_FIRST)
    result = solve_distribution(data, ProxSuiteBackend())
    sol = result.stages[0]
    sol.x = sol.x + 0.1
    assert kkt_residuals(result.problems[0], sol)["dual"] > 1e-3


@pytest.mark.parametrize("limit", ["torque_high", "torque_low", "capacity"])
def test_the_fast_path_gives_way_to_the_solver_when_a_limit_would_bind(limit):
    """The distributor's own limit check: an answer past one torque or capacity limit is never fast."""
    wrench = np.array([0.0, 0.0, 13.0, 0.0, 0.0, 0.0])
    target = np.array([10.0, 0.0, 0.0, 0.0])
    dist = _distributor()
    free, result, _ = dist.distribute(_states(), CENTER, wrench, target, Priority.HIC_FIRST)
    assert result.fast_path
    states = _states()
    capacities = (3.0, 6.0)
    if limit == "capacity":
        # the SV3X may carry less than the z force the free answer gives it
        capacities = (0.9 * abs(free[0, 2]) / 9.81, 6.0)
    else:
        k = 0 if limit == "torque_high" else 1
        j = int(np.argmax(np.abs(free[k])))
        value = free[k, j]
        high, low = 500.0 * np.ones(6), -500.0 * np.ones(6)
        if limit == "torque_high":
            high[j] = 0.9 * value if value > 0 else 500.0
            low[j] = -500.0 if value > 0 else 1.1 * value
        else:
            low[j] = 0.9 * value if value < 0 else -500.0
            high[j] = 500.0 if value < 0 else 1.1 * value
        # unit torque map: each limit applies to the grasp wrench component itself
        s = states[k]
        states[k] = ArmState(s.pose, s.twist, s.wrench, s.torque_map, low, high)
    dist = _distributor(capacities=capacities)
    x, result, _ = dist.distribute(states, CENTER, wrench, target, Priority.HIC_FIRST)
    assert not result.fast_path and result.ok
    c, lo, hi = dist.limits(states)
    assert np.all(c @ x.ravel() <= hi + 1e-6) and np.all(c @ x.ravel() >= lo - 1e-6)


def test_a_qp_past_daqps_iteration_budget_fails_flagged_never_late():
    """The budget bounds a cycle's QP work: out of it, the result says so (the distributor then falls back)."""
    from solvers.backends import DaqpBackend

    for priority in (Priority.HIC_FIRST, Priority.INTERNAL_FIRST, Priority.WEIGHTED):
        result = solve_distribution(conflict_problem(priority), DaqpBackend(iter_limit=1))
        assert not result.ok and "max_iter" in result.status, result.status
        assert solve_distribution(conflict_problem(priority), DaqpBackend()).ok
