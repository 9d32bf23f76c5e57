"""Grasp geometry: W maps grasp wrenches to the object wrench; the internal map spans its null space."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from models.grasp import grasp_matrix, internal_basis, internal_map, skew, squeeze_directions
from models.so3 import cross, exp, log


def _points(seed, n):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.3, 0.3, size=(n, 3)), rng


@given(st.integers(0, 10_000), st.integers(2, 6))
@settings(max_examples=40, deadline=None)
def test_grasp_matrix_sums_forces_and_moments(seed, n):
    points, rng = _points(seed, n)
    center = rng.uniform(-0.1, 0.1, 3)
    wrenches = rng.normal(size=(n, 6))
    expected_force = wrenches[:, :3].sum(axis=0)
    expected_moment = sum(np.cross(p - center, w[:3]) + w[3:] for p, w in zip(points, wrenches))
    np.testing.assert_allclose(grasp_matrix(points, center) @ wrenches.ravel(), np.r_[expected_force, expected_moment],
                               atol=1e-12)


@given(st.integers(0, 10_000), st.integers(2, 6))
@settings(max_examples=40, deadline=None)
def test_internal_basis_is_the_null_space_and_inverts_the_internal_map(seed, n):
    points, _ = _points(seed, n)
    e = internal_basis(points)
    assert e.shape == (6 * n, 6 * (n - 1))
    np.testing.assert_allclose(grasp_matrix(points, np.zeros(3)) @ e, 0.0, atol=1e-10)
    np.testing.assert_allclose(internal_map(n) @ e, np.eye(6 * (n - 1)), atol=1e-10)


def test_equal_sharing_has_no_internal_force_and_a_squeeze_is_positive():
    points = np.array([[-0.065, 0, 0.42], [0.065, 0, 0.42]])
    share = np.r_[0, 0, 6.4, 0, 0, 0]
    np.testing.assert_allclose(internal_map(2) @ np.r_[share, share], 0.0)
    e = squeeze_directions(points)[0]
    squeeze = np.r_[5.0 * e, 0, 0, 0, -5.0 * e, 0, 0, 0]  # each claw pushes 5 N toward the other
    internal = internal_map(2) @ squeeze
    assert internal[:3] @ e == 5.0


@given(st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_so3_log_inverts_exp(v):
    v = np.array(v)
    if np.linalg.norm(v) >= np.pi - 1e-3:
        v = v / np.linalg.norm(v) * (np.pi - 1e-3)
    np.testing.assert_allclose(log(exp(v)), v, atol=1e-8)
    np.testing.assert_allclose(exp(v) @ exp(v).T, np.eye(3), atol=1e-12)


def test_cross_matches_numpy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(cross(a, b), np.cross(a, b), atol=1e-15)
        np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-15)
