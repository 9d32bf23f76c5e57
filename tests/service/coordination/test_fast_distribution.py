"""The distributor's compiled fast path against the numpy equality solution and limit check it stands for."""

import numpy as np
import pytest

from models.grasp import grasp_matrix
from service.coordination.distributor import LoadDistributor
from service.coordination.fast_distribution import FastDistribution
from service.wire.messages import ArmState
from solvers.backends import make_backend
from solvers.distribution import FAST_PATH_MARGIN, equality_rows_solution


def _random_states(rng, n, headroom):
    states = []
    for _ in range(n):
        pose = np.eye(4)
        pose[:3, 3] = rng.uniform(-0.3, 0.3, 3)
        torque_map = rng.normal(size=(6, 6))  # row-major, as the robots send it (J^T)
        low, high = -headroom * rng.uniform(0.5, 1.5, 6), headroom * rng.uniform(0.5, 1.5, 6)
        states.append(ArmState(pose, np.zeros(6), np.zeros(6), torque_map, low, high))
    return states


def _numpy_fits(dist, states, x):
    cap = np.array(dist._capacity_flat)
    if np.any(np.abs(x) * (1 + FAST_PATH_MARGIN) + FAST_PATH_MARGIN > cap):
        return False
    for i, s in enumerate(states):
        t = s.torque_map @ x[6 * i : 6 * i + 6]
        slack = FAST_PATH_MARGIN * (1 + np.abs(t))
        if np.any(t + slack > s.torque_high) or np.any(t - slack < s.torque_low):
            return False
    return True


@pytest.mark.parametrize("n", [2, 3, 4])
def test_compiled_fast_path_equals_the_equality_solution_and_its_limit_check(n):
    rng = np.random.default_rng(40 + n)
    dist = LoadDistributor(list(rng.uniform(2.0, 8.0, n)), make_backend("proxsuite"))
    fits_seen = set()
    for trial in range(60):
        states = _random_states(rng, n, headroom=rng.choice([2.0, 200.0, 2000.0]))
        center = rng.uniform(-0.05, 0.05, 3)
        scale = rng.choice([0.2, 5.0])
        wrench, internal = rng.normal(scale=scale, size=6), rng.normal(scale=scale, size=4 * (n - 1))
        points = np.array([s.pose[:3, 3] for s in states])
        expected = equality_rows_solution(grasp_matrix(points, center), wrench, dist.internal_rows(points), internal,
                                          dist.Q)
        x, fits, r_hic, r_int = dist._fast(states, center, wrench, internal)
        np.testing.assert_allclose(x, expected, rtol=1e-9, atol=1e-9)
        assert fits == _numpy_fits(dist, states, expected)
        fits_seen.add(fits)
        assert r_hic < 1e-9 and r_int < 1e-9  # the equality solution meets both objectives exactly
    assert fits_seen == {True, False}  # both verdicts were exercised


def test_a_degenerate_geometry_is_never_fast():
    dist = LoadDistributor([3.0, 6.0], make_backend("proxsuite"))
    rng = np.random.default_rng(7)
    states = _random_states(rng, 2, headroom=500.0)
    states[1] = ArmState(states[0].pose, *[getattr(states[1], f) for f in ("twist", "wrench", "torque_map",
                                                                             "torque_low", "torque_high")])
    x, fits, _, _ = dist._fast(states, np.zeros(3), np.ones(6), np.ones(4))  # both grasps at one point
    assert not fits


def test_the_packed_layout_is_checked_by_size():
    fast = FastDistribution(2, np.ones(12), np.ones(12), FAST_PATH_MARGIN)
    assert fast.function.size1_in(0) == 3 + 6 + 4 + 76 * 2 + 12 * 2
    assert fast.function.size1_out(0) == 12 + 3


def test_an_input_that_does_not_fit_is_named_and_nothing_is_evaluated(rng):
    fast = FastDistribution(2, np.ones(12), np.ones(12), FAST_PATH_MARGIN)
    states = _random_states(rng, 2, headroom=500.0)
    good = fast(states, np.zeros(3), np.ones(6), np.ones(4))
    after_good = fast._out.copy()
    with pytest.raises(ValueError, match=r"internal_target must be 4 numbers, got shape \(3,\)"):
        fast(states, np.full(3, 0.01), np.full(6, 2.0), np.ones(3))
    np.testing.assert_array_equal(fast._out, after_good)  # not evaluated on what was half copied in
    with pytest.raises(ValueError, match="got 1 states"):
        fast(states[:1], np.zeros(3), np.ones(6), np.ones(4))
    # numbers numpy can cast take the slower copy and give the same answer
    for center in (np.zeros(3, dtype=np.int64), [0.0, 0.0, 0.0], np.zeros(3, dtype=">f8")):
        again = fast(states, center, np.ones(6), np.ones(4))
        np.testing.assert_array_equal(again[0], good[0])
        assert again[1:] == good[1:]
