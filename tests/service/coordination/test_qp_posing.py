"""The compiled two-arm posing against the numpy posing it stands for (solvers.distribution), and the
closed-form M^-1 against the inverse of M."""

import numpy as np
import pytest

from models.so3 import exp as so3_exp
from service.coordination.distributor import LoadDistributor
from service.coordination.friction import FrictionSpec
from service.coordination.qp_posing import QPPosing
from service.wire.messages import ArmState
from solvers.backends import make_backend
from solvers.distribution import FAST_PATH_MARGIN, equality_solution, objective_coordinates, solve_posed, within_limits
from solvers.priority import Priority

FRICTION = FrictionSpec(mu=0.5, torsion=0.01, pad_half_size=0.03, min_normal=2.0)


def _states(rng, headroom):
    """Two grasps 0.13 m apart on a random axis, each pad's normal (z) into the object along it, turned about
    it at random and tilted a little (the friction rows turn with the pad)."""
    states, axis = [], rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    for side in (-1.0, 1.0):
        normal = -side * axis
        x = np.cross(normal, rng.normal(size=3))
        x /= np.linalg.norm(x)
        pose = np.eye(4)
        pose[:3, :3] = so3_exp(rng.normal(scale=0.05, size=3)) @ np.column_stack([x, np.cross(normal, x), normal])
        pose[:3, 3] = side * 0.065 * axis
        low, high = -headroom * rng.uniform(0.5, 1.5, 6), headroom * rng.uniform(0.5, 1.5, 6)
        states.append(ArmState(pose, np.zeros(6), np.zeros(6), rng.normal(size=(6, 6)), low, high))
    return states


@pytest.mark.parametrize("friction", [None, FRICTION])
def test_the_compiled_posing_equals_numpys(friction):
    rng = np.random.default_rng(3)
    dist = LoadDistributor([3.0, 6.0], make_backend("daqp"), friction=friction)
    posing = QPPosing(dist.Q, np.array(dist._capacity_flat), FAST_PATH_MARGIN, friction)
    verdicts, solved = set(), 0
    for _ in range(60):
        states = _states(rng, rng.choice([2.0, 2000.0]))
        center = rng.uniform(-0.01, 0.01, 3)
        wrench, internal = rng.normal(scale=0.3, size=6), np.r_[rng.uniform(3.0, 8.0), rng.normal(scale=0.01, size=3)]
        data = dist.problem(states, center, wrench, internal, "hic_first")
        x_eq = equality_solution(data)
        expected = objective_coordinates(data, data.A_free @ x_eq)
        x, fits, r_hic, r_int, posed = posing(states, center, wrench, internal)
        np.testing.assert_allclose(x, x_eq, rtol=1e-9, atol=1e-9)
        assert fits == within_limits(data, x_eq)
        verdicts.add(fits)
        m = np.vstack([data.W, data.A_int, data.A_free])
        np.testing.assert_allclose(m @ posed.to_wrenches, np.eye(12), atol=1e-9)
        for name in ("to_wrenches", "limit_rows", "lower", "upper", "target"):
            want, got = getattr(expected, name), getattr(posed, name)
            assert np.array_equal(np.isfinite(want), np.isfinite(got)), name
            finite = np.isfinite(want)
            np.testing.assert_allclose(got[finite], want[finite], rtol=1e-9, atol=1e-9, err_msg=name)
            assert np.array_equal(got[~finite], want[~finite]), name
        np.testing.assert_allclose(np.linalg.norm(posed.limit_rows, axis=1), 1.0)
        for priority in (Priority.HIC_FIRST, Priority.INTERNAL_FIRST):  # the direct tries, posed in the graph
            ours = solve_posed(posed, priority, (1.0, 1.0), make_backend("daqp"))
            numpys = solve_posed(expected, priority, (1.0, 1.0), make_backend("daqp"))
            assert ours.status == numpys.status and (ours.out_of_reach is None) == (numpys.out_of_reach is None)
            if ours.ok:  # (some of these random limits leave no answer: both say so)
                solved += 1
                np.testing.assert_allclose(ours.x, numpys.x, rtol=0, atol=1e-8)
    assert verdicts == {True, False} and solved > 40
