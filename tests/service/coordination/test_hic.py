"""The HIC's equations in their limiting cases, and the F_e estimators of eqs. (5)-(7)."""

import numpy as np
import pytest

from service.coordination.force_estimation import (
    FilteredFiniteDifference,
    FiniteDifference,
    MomentumObserver,
    object_bias,
)
from service.coordination.hic import HybridImpedanceController, expected_acceleration
from service.coordination.planner import Reference

M = np.array([10.0, 10, 10, 0.2, 0.2, 0.2])
B = np.array([600.0, 600, 600, 12, 12, 12])
K = np.array([9000.0, 9000, 9000, 180, 180, 180])


def _random(rng, n=6):
    return rng.normal(size=n)


# The paper's F_e and F_d in eqs. (1)-(4) are the object's push on the environment: minus tandem's.


def test_selection_identity_gives_eq1():
    rng = np.random.default_rng(1)
    a_d, v_d, e, v, f_d, f_e = (_random(rng) for _ in range(6))
    acc = expected_acceleration(np.eye(6), M, B, K, a_d, v_d, e, v, f_d, f_e)
    # eq. (1): M (a_d - a) + B (v_d - v) + K (r_d - r) = F_e(paper) = -F_e, with a the expected acceleration
    np.testing.assert_allclose(M * (a_d - acc) + B * (v_d - v) + K * e, -f_e, atol=1e-10)


def test_selection_zero_gives_eq2():
    rng = np.random.default_rng(2)
    a_d, v_d, e, v, f_d, f_e = (_random(rng) for _ in range(6))
    acc = expected_acceleration(np.zeros((6, 6)), M, B, K, a_d, v_d, e, v, f_d, f_e)
    # eq. (2): M a + B v = F_d(paper) - F_e(paper) = F_e - F_d; the reference and position error play no part
    np.testing.assert_allclose(M * acc + B * v, f_e - f_d, atol=1e-10)


def test_force_direction_presses_until_the_wall_pushes_back_f_d():
    """Eq. (9) against a spring wall below the object: the steady state is F_e = F_d."""
    k_e, f_d, dt = 5000.0, 10.0, 0.001
    S = np.diag([1, 1, 0, 1, 1, 1.0])
    z, vz = 0.0, 0.0  # z: height above the wall's surface (negative: pressed in)
    for _ in range(5000):
        f_e = np.zeros(6)
        f_e[2] = k_e * max(0.0, -z)
        acc = expected_acceleration(S, M, B, K, np.zeros(6), np.zeros(6), np.zeros(6), np.r_[0, 0, vz, 0, 0, 0],
                                    np.r_[0, 0, f_d, 0, 0, 0], f_e)
        vz += dt * acc[2]
        z += dt * vz
    assert k_e * -z == pytest.approx(f_d, rel=1e-6)


def test_mixed_selection_splits_the_directions(rng):
    S = np.diag([1, 1, 0, 1, 1, 1.0])
    a_d, v_d, e, v, f_d, f_e = (_random(rng) for _ in range(6))
    acc = expected_acceleration(S, M, B, K, a_d, v_d, e, v, f_d, f_e)
    full = expected_acceleration(np.eye(6), M, B, K, a_d, v_d, e, v, f_d, f_e)
    force = expected_acceleration(np.zeros((6, 6)), M, B, K, a_d, v_d, e, v, f_d, f_e)
    np.testing.assert_allclose(acc[[0, 1, 3, 4, 5]], full[[0, 1, 3, 4, 5]])
    assert acc[2] == pytest.approx(force[2])


def test_driving_wrench_is_eq8():
    hic = HybridImpedanceController(0.001, np.eye(6), M, B, K, 1.3, np.diag([5e-3] * 3))
    pose = np.eye(4)
    hic.reset(pose)
    ref = Reference(np.array([0.001, 0, 0]), np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3),
                    np.zeros(6), np.zeros(6))
    f_e = np.array([0.5, 0, 0, 0, 0, 0])
    out = hic.update(ref, pose, np.zeros(6), f_e)
    # a push along +x in a position direction: the object yields along +x beyond the reference's pull
    assert out.acceleration[0] > expected_acceleration(np.eye(6), M, B, K, np.zeros(6), np.zeros(6),
                                                       np.r_[0.001, 0, 0, 0, 0, 0], np.zeros(6), np.zeros(6),
                                                       np.zeros(6))[0]
    expected = np.r_[1.3 * out.acceleration[:3], 5e-3 * out.acceleration[3:]] + object_bias(1.3, np.eye(3) * 5e-3,
                                                                                            np.zeros(3)) - f_e
    np.testing.assert_allclose(out.wrench, expected, atol=1e-12)
    # the expected motion is the integral of the expected acceleration
    np.testing.assert_allclose(out.twist, 0.001 * out.acceleration)


def _object_run(estimator, f_e_true, steps=400, dt=0.001):
    """Integrate a rigid object under a known W F_C and F_e; feed the estimator the exact states."""
    mass = 1.3
    p, v = np.zeros(3), np.zeros(3)
    out = None
    for k in range(steps):
        applied = np.array([0.3 * np.sin(3 * k * dt), 0.0, mass * 9.81 + 0.2, 0, 0, 0])  # W F_C
        acc = (applied[:3] + f_e_true[:3] - np.array([0, 0, mass * 9.81])) / mass
        v_next = v + dt * acc
        p_next = p + dt * v_next
        out = estimator.update(np.r_[p_next, 0, 0, 0], np.r_[v_next, 0, 0, 0], np.eye(3), applied)
        p, v = p_next, v_next
    return out


@pytest.mark.parametrize("variant", ["eq5", "eq6"])
def test_eq7_recovers_a_known_applied_wrench(variant):
    f_e = np.array([0.0, 1.5, -2.0, 0, 0, 0])
    est = FiniteDifference(0.001, 1.3, np.diag([5.6e-3] * 3), variant)
    # eq. (7) with exact finite differences of a semi-implicit Euler trajectory: within a cycle's change
    np.testing.assert_allclose(_object_run(est, f_e)[:3], f_e[:3], atol=0.01)


def test_observer_and_filter_converge_to_the_applied_wrench():
    f_e = np.array([0.0, 1.5, -2.0, 0, 0, 0])
    for est in (MomentumObserver(0.001, 1.3, np.diag([5.6e-3] * 3)),
                FilteredFiniteDifference(0.001, 1.3, np.diag([5.6e-3] * 3))):
        np.testing.assert_allclose(_object_run(est, f_e)[:3], f_e[:3], atol=0.02)


@pytest.mark.parametrize("kind", ["eq5", "eq6", "filtered", "observer"])
def test_replaying_a_series_equals_updating_sample_by_sample(kind, rng):
    from models.so3 import exp as exp_so3
    from service.coordination.force_estimation import REPLAY_CHUNK, make_estimator

    n = 2 * REPLAY_CHUNK + 37  # whole chunks and a partial one
    pose6, twist, wrench = (rng.normal(scale=0.1, size=(n, 6)) for _ in range(3))
    rotation = np.array([exp_so3(rng.normal(scale=0.5, size=3)) for _ in range(n)])
    inertia = np.diag([5.6e-3, 4.1e-3, 3.0e-3])  # not isotropic: the rotation matters
    one_by_one, replayed = make_estimator(kind, 0.001, 1.3, inertia), make_estimator(kind, 0.001, 1.3, inertia)
    expected = np.array([one_by_one.update(*row) for row in zip(pose6, twist, rotation, wrench)])
    np.testing.assert_allclose(replayed.replay(pose6, twist, rotation, wrench), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(replayed.state, one_by_one.state, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["eq5", "eq6", "observer"])
def test_estimators_take_uneven_samples(kind):
    """A real-time service samples the object every 1-4 ms: the estimates take the time between samples. On a
    constant acceleration sampled unevenly, eq. (5) and eq. (6) give it exactly and eq. (7) the applied F_e;
    the observer converges to it. Replayed with the same steps, the same estimates."""
    from service.coordination.force_estimation import make_estimator

    mass, f_e = 1.3, np.array([0.0, 1.5, -2.0, 0, 0, 0])
    applied = np.array([0.0, 0.0, mass * 9.81, 0, 0, 0])  # W F_C holds the weight: F_e alone accelerates it
    acc = f_e[:3] / mass
    rng = np.random.default_rng(7)
    steps = rng.integers(1, 5, size=600) * 0.001
    times = np.cumsum(steps)
    pose6 = np.array([np.r_[0.5 * acc * t**2, 0, 0, 0] for t in times])
    twist = np.array([np.r_[acc * t, 0, 0, 0] for t in times])
    rotation = np.repeat(np.eye(3)[None], len(times), axis=0)
    wrench = np.repeat(applied[None], len(times), axis=0)
    one_by_one, replayed = (make_estimator(kind, 0.001, mass, np.diag([5.6e-3] * 3)) for _ in range(2))
    estimates = np.array([one_by_one.update(*row) for row in zip(pose6, twist, rotation, wrench, steps)])
    np.testing.assert_allclose(estimates[-1][:3], f_e[:3], atol=1e-6 if kind != "observer" else 1e-3)
    np.testing.assert_allclose(replayed.replay(pose6, twist, rotation, wrench, steps), estimates, rtol=1e-12,
                               atol=1e-12)
