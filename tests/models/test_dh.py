"""DH kinematics: docs/architecture.md tables, an independent product of elementary transforms, finite differences."""

import numpy as np
import pytest

from models.arms import ARMS
from models.dh import fixed_part, forward_kinematics, geometric_jacobian, rot_x, rot_z
from models.ik import pose_error, solve_ik


def _elementary(alpha, a, theta, d):
    """Rot_x(alpha) Trans_x(a) Rot_z(theta) Trans_z(d), written out as four 4x4 factors."""
    rx = np.eye(4)
    rx[:3, :3] = rot_x(alpha)
    tx = np.eye(4)
    tx[0, 3] = a
    rz = np.eye(4)
    rz[:3, :3] = rot_z(theta)
    tz = np.eye(4)
    tz[2, 3] = d
    return rx @ tx @ rz @ tz


# docs/architecture.md, in mm and rad: [alpha, a, d, theta_offset]
TABLES_MM = {
    "up6": [[0, 0, 0, 0], [-np.pi / 2, 150, 0, -np.pi / 2], [0, 570, 0, 0], [-np.pi / 2, 130, 640, 0],
            [np.pi / 2, 0, 0, np.pi / 2], [-np.pi / 2, 0, 95, 0]],
    "sv3x": [[0, 0, 0, 0], [-np.pi / 2, 150, 0, -np.pi / 2], [0, 260, 0, 0], [-np.pi / 2, 60, 260, 0],
             [np.pi / 2, 0, 0, 0], [-np.pi / 2, 0, 90, 0]],
}


@pytest.mark.parametrize("name", ["up6", "sv3x"])
def test_forward_kinematics_equals_the_tables(name):
    rng = np.random.default_rng(10)
    spec = ARMS[name]
    for _ in range(50):
        q = rng.uniform(spec.lower, spec.upper)
        expected = np.eye(4)
        for (alpha, a, d, off), qi in zip(TABLES_MM[name], q):
            expected = expected @ _elementary(alpha, a / 1000.0, qi + off, d / 1000.0)
        np.testing.assert_allclose(forward_kinematics(spec.dh, q), expected, atol=1e-13)


@pytest.mark.parametrize("name", ["up6", "sv3x"])
def test_reach_matches_the_manufacturers_figure(name):
    spec = ARMS[name]
    a2, a3, a4, d4 = spec.dh[1].a, spec.dh[2].a, spec.dh[3].a, spec.dh[3].d
    reach = a2 + a3 + np.hypot(a4, d4)
    assert reach == pytest.approx({"up6": 1.373, "sv3x": 0.677}[name], abs=0.001)


def test_fixed_part_is_the_transform_at_zero():
    for spec in ARMS.values():
        for row in spec.dh:
            position, rotation = fixed_part(row)
            t = _elementary(row.alpha, row.a, row.theta_offset, row.d)
            np.testing.assert_allclose(position, t[:3, 3], atol=1e-15)
            np.testing.assert_allclose(rotation, t[:3, :3], atol=1e-15)


@pytest.mark.parametrize("name", ["up6", "sv3x"])
def test_geometric_jacobian_equals_finite_differences(name):
    spec = ARMS[name]
    tool = np.eye(4)
    tool[:3, 3] = [0.02, -0.01, 0.1]
    rng = np.random.default_rng(11)
    h = 1e-6
    for _ in range(10):
        q = rng.uniform(spec.lower, spec.upper)
        numeric = np.zeros((6, 6))
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            plus, minus = forward_kinematics(spec.dh, q + dq, tool), forward_kinematics(spec.dh, q - dq, tool)
            numeric[:, j] = pose_error(plus, minus) / (2 * h)
        np.testing.assert_allclose(geometric_jacobian(spec.dh, q, tool), numeric, atol=1e-8)


def test_ik_round_trip():
    spec = ARMS["sv3x"]
    rng = np.random.default_rng(12)
    q_true = rng.uniform(spec.lower * 0.5, spec.upper * 0.5)
    target = forward_kinematics(spec.dh, q_true)
    q = solve_ik(spec.dh, target, q_true + 0.05, spec.lower, spec.upper)
    assert np.linalg.norm(pose_error(target, forward_kinematics(spec.dh, q))) < 1e-9


def test_pose_error_is_the_log_map_near_pi():
    a = np.eye(4)
    b = np.eye(4)
    b[:3, :3] = rot_z(np.pi - 1e-8)
    err = pose_error(b, a)
    assert np.linalg.norm(err[3:]) == pytest.approx(np.pi - 1e-8, abs=1e-6)
    np.testing.assert_allclose(np.abs(err[3:] / np.linalg.norm(err[3:])), [0, 0, 1], atol=1e-6)
