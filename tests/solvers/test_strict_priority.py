"""Strict priorities are strict: in hic_first and internal_first the higher objective's residual is what it
is when that objective is solved alone within the limits, by an independent solver (scipy's SLSQP on the
grasp wrenches), within 1e-6 of its target's size; on problems where capacity, joint torques or the pads'
friction bind."""

import numpy as np
import pytest
from scipy.optimize import minimize

from service.coordination.distributor import LoadDistributor
from service.coordination.friction import FrictionSpec
from service.wire.messages import ArmState
from solvers.backends import make_backend
from solvers.distribution import solve_distribution
from solvers.priority import Priority
from tests.solvers.test_distribution import conflict_problem

PADS = FrictionSpec(mu=0.36, torsion=0.01, pad_half_size=0.03, min_normal=2.0)
LOOP_BACKENDS = ["daqp", "proxsuite", "osqp"]


def _alone(rows: np.ndarray, target: np.ndarray, data) -> float:
    """min |rows x - target| subject to the limits, by SLSQP from x = 0."""
    c, lo, hi = data.C, data.lower, data.u
    up, down = np.isfinite(hi), np.isfinite(lo)
    constraints = [{"type": "ineq", "fun": lambda x: (hi - c @ x)[up], "jac": lambda x: -c[up]},
                   {"type": "ineq", "fun": lambda x: (c @ x - lo)[down], "jac": lambda x: c[down]}]
    result = minimize(lambda x: 0.5 * np.sum((rows @ x - target) ** 2), np.zeros(rows.shape[1]),
                      jac=lambda x: rows.T @ (rows @ x - target), constraints=constraints, method="SLSQP",
                      options={"ftol": 1e-15, "maxiter": 2000})
    # status 8: no descent left at this precision, as good as it gets (an answer short of the optimum only
    # makes the comparison easier to pass, never to fail)
    assert result.status in (0, 8), result.message
    cx = c @ result.x
    assert np.all(cx <= hi + 1e-9) and np.all(cx >= lo - 1e-9), "SLSQP left the limits"
    return float(np.linalg.norm(rows @ result.x - target))


def _frictional_problems(count: int, seed: int = 5) -> list:
    """Two pads 130 mm apart along x pushing along it, mu 0.36 (as the frictional task): a lift, a sideways
    push and a squeeze from easy to beyond what capacity (the SV3X's 29.4 N) and friction allow."""
    rng = np.random.default_rng(seed)
    dist = LoadDistributor([3.0, 6.0], make_backend("daqp"), friction=PADS)
    problems = []
    for _ in range(count):
        states = []
        for side in (-1.0, 1.0):
            pose = np.eye(4)
            pose[:3, :3] = np.column_stack([[0, 1.0, 0], [0, 0, side], [-side, 0, 0]])  # z into the box
            pose[:3, 3] = [0.065 * side, 0.0, 0.42]
            headroom = rng.choice([30.0, 1000.0])
            states.append(ArmState(pose, np.zeros(6), np.zeros(6), np.eye(6), -headroom * np.ones(6),
                                   headroom * np.ones(6)))
        wrench = np.r_[rng.normal(0, 3, 2), rng.uniform(8, 30), rng.normal(0, 0.2, 3)]
        internal = np.r_[rng.uniform(2, 40), rng.normal(0, 0.05, 3)]
        problems.append(lambda priority, s=states, w=wrench, t=internal: dist.problem(s, np.array([0, 0, 0.42]), w,
                                                                                       t, priority))
    return problems


PROBLEMS = [("conflict", lambda priority: conflict_problem(priority))] + [
    (f"frictional_{k}", make) for k, make in enumerate(_frictional_problems(12))]


@pytest.mark.parametrize("backend", LOOP_BACKENDS)
@pytest.mark.parametrize("priority", [Priority.HIC_FIRST, Priority.INTERNAL_FIRST])
def test_the_higher_objective_gives_up_nothing_to_the_lower(backend, priority):
    solver, binding = make_backend(backend), 0
    for name, make in PROBLEMS:
        data = make(priority)
        result = solve_distribution(data, solver)
        # OSQP (ADMM) may run out of iterations in a second stage whose feasible set is nearly one point; the
        # first stage's answer stands then, flagged, and it is the one to hold strict
        assert result.ok or (backend == "osqp" and result.status.startswith("stage2_")), (name, result.status)
        binding += not result.fast_path
        rows, target = ((data.W, data.wrench_target) if priority == Priority.HIC_FIRST
                        else (data.A_int, data.internal_target))
        attained = result.hic_residual if priority == Priority.HIC_FIRST else result.internal_residual
        alone = _alone(rows, target, data)
        assert attained - alone <= 1e-6 * max(1.0, np.linalg.norm(target)), (name, attained, alone)
        cx = data.C @ result.x
        assert np.all(cx <= data.u + 1e-6) and np.all(cx >= data.lower - 1e-6), name
    assert binding >= len(PROBLEMS) // 2  # limits bind in most of them
