"""The synthesizers invert the decomposer and the distributor; the planner's profile is bounded and at rest at its
ends."""

import numpy as np
import pytest

from models.box import BoxSpec, grasp_positions, grasp_rotations
from models.grasp import grasp_matrix
from models.so3 import exp
from service.coordination.decomposer import decompose, rigid_twist
from service.coordination.distributor import LoadDistributor
from service.coordination.planner import PEAK_SPEED_FACTOR, PathPlanner, rectangle_moves, waypoint_moves
from service.coordination.synthesizers import synthesize_forces, synthesize_motion
from service.wire.messages import ArmState
from solvers.backends import ProxSuiteBackend


def _box_T_grasps():
    out = []
    for rot, pos in zip(grasp_rotations(), grasp_positions(BoxSpec())):
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = rot, pos
        out.append(t)
    return out


def _pose(rng):
    t = np.eye(4)
    t[:3, :3] = exp(rng.normal(scale=0.3, size=3))
    t[:3, 3] = rng.normal(scale=0.2, size=3)
    return t


def test_movement_synthesizer_inverts_the_decomposer():
    rng = np.random.default_rng(31)
    box_T = _box_T_grasps()
    for _ in range(20):
        pose, pose_s = _pose(rng), _pose(rng)
        twist, twist_s, acc_s = rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
        grasps = [pose @ b for b in box_T]
        grasp_twists = [rigid_twist(twist, pose[:3, 3], g[:3, 3]) for g in grasps]
        back_pose, back_twist = synthesize_motion(grasps, box_T, grasp_twists)
        np.testing.assert_allclose(back_pose, pose, atol=1e-12)
        np.testing.assert_allclose(back_twist, twist, atol=1e-12)
        setpoints = decompose(pose_s, twist_s, acc_s, pose, twist, grasps, grasp_twists)
        s_pose, s_twist = synthesize_motion([s[0] for s in setpoints], box_T, [s[1] for s in setpoints])
        np.testing.assert_allclose(s_pose, pose_s, atol=1e-12)
        np.testing.assert_allclose(s_twist, twist_s, atol=1e-12)


def test_force_synthesizer_inverts_the_distributor():
    points = np.array([[-0.065, 0.01, 0.40], [0.065, -0.01, 0.43]])
    center = points.mean(axis=0)
    states = []
    for p in points:
        pose = np.eye(4)
        pose[:3, 3] = p
        states.append(ArmState(pose, np.zeros(6), np.zeros(6), np.eye(6), -1e3 * np.ones(6), 1e3 * np.ones(6)))
    dist = LoadDistributor([3.0, 6.0], ProxSuiteBackend())
    wrench = np.array([1.0, -2.0, 12.75, 0.1, -0.05, 0.02])
    x, _, _ = dist.distribute(states, center, wrench, np.array([8.0, 0.01, -0.02, 0.03]), "hic_first")
    object_wrench, internal, squeezes = synthesize_forces(points, center, x)
    np.testing.assert_allclose(object_wrench, wrench, atol=1e-9)
    assert squeezes[0] == pytest.approx(8.0)
    np.testing.assert_allclose(internal[3:], [0.01, -0.02, 0.03], atol=1e-9)
    np.testing.assert_allclose(grasp_matrix(points, center) @ x.ravel(), wrench, atol=1e-9)


def test_rectangle_reference_is_at_rest_at_its_ends_and_bounded():
    moves = rectangle_moves(0.2, 0.15, 0.1, 0.3, 1)
    plan = PathPlanner(np.array([0, 0, 0.42]), moves, np.eye(3), 1.3)
    start, end = plan.reference(0.0), plan.reference(plan.duration)
    np.testing.assert_allclose(end.position, start.position, atol=1e-12)
    for ref in (start, end):
        np.testing.assert_allclose(ref.velocity, 0.0, atol=1e-12)
        np.testing.assert_allclose(ref.acceleration, 0.0, atol=1e-12)
    assert plan.max_speed() <= 0.1 + 1e-9
    # jerk bound: each move contributes at most 60 |d| / T^3 (two overlap at a blended corner)
    t = np.arange(0.0, plan.duration, 1e-3)
    acc = np.array([plan.reference(x).acceleration for x in t])
    jerk = np.abs(np.diff(acc, axis=0)) / 1e-3
    bound = 2 * max(60.0 * np.linalg.norm(m.displacement) / m.duration**3 for m in moves)
    assert jerk.max() <= bound * 1.01
    # the rectangle's corners are visited (within the blend), in the Y-Z plane only
    pos = np.array([plan.reference(x).position for x in t])
    np.testing.assert_allclose(pos[:, 0], 0.0, atol=1e-12)
    assert pos[:, 1].min() == pytest.approx(-0.1, abs=1e-6) and pos[:, 1].max() == pytest.approx(0.1, abs=1e-3)
    assert pos[:, 2].min() == pytest.approx(0.42 - 0.075, abs=1e-3)


def test_min_jerk_edge_peaks_at_its_speed():
    moves = rectangle_moves(0.2, 0.15, 0.1, 0.0, 1)
    assert moves[1].duration == pytest.approx(PEAK_SPEED_FACTOR * 0.2 / 0.1)
    plan = PathPlanner(np.zeros(3), moves[1:2], np.eye(3), 1.3)
    ref = plan.reference(moves[1].start + moves[1].duration / 2)
    assert np.linalg.norm(ref.velocity) == pytest.approx(0.1, rel=1e-9)


def test_waypoints_are_reached_at_their_times():
    plan = PathPlanner(np.zeros(3), waypoint_moves([(1.0, 0.05, 0.0), (2.5, 0.05, 0.03)]), np.eye(3), 1.3)
    np.testing.assert_allclose(plan.reference(1.0).position, [0, 0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(plan.reference(2.5).position, [0, 0.05, 0.03], atol=1e-12)
