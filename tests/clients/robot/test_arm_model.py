"""The controller-side arm model (Pinocchio) against MuJoCo, finite differences and its own definitions."""

import mujoco
import numpy as np
import pytest

from clients.checks.models import check_jacobians_fd, check_pinocchio_vs_mujoco
from clients.robot.arm_model import ArmModel
from models.arms import ARMS
from models.mjcf import arm_mjcf


def test_pinocchio_agrees_with_mujoco_at_100_states():
    for result in check_pinocchio_vs_mujoco(samples=100, seed=21):
        assert result.passed, result


def test_grasp_jacobians_equal_finite_differences():
    for result in check_jacobians_fd(samples=10, seed=22):
        assert result.passed, result


@pytest.mark.parametrize("name", ["up6", "sv3x"])
def test_operational_space_model_predicts_mujoco_acceleration(name):
    """tau = J^T (Lambda a + mu) must give the grasp frame the acceleration a (eq. 15 without the force terms)."""
    spec = ARMS[name]
    model = mujoco.MjModel.from_xml_string(arm_mjcf(spec))
    data = mujoco.MjData(model)
    arm = ArmModel(spec, np.eye(4))
    rng = np.random.default_rng(23)
    site = model.site(f"{name}/grasp").id
    jp, jr = np.zeros((3, 6)), np.zeros((3, 6))
    for _ in range(10):
        q = rng.uniform(arm.lower * 0.8, arm.upper * 0.8)
        dq = rng.uniform(-0.5, 0.5, 6)
        a = rng.normal(size=6)
        arm.update(q, dq)
        tau = arm.jacobian.T @ (arm.op_inertia @ a + arm.op_bias) + np.array(spec.damping) * dq
        data.qpos[:], data.qvel[:], data.qfrc_applied[:] = q, dq, tau
        mujoco.mj_forward(model, data)
        mujoco.mj_jacSite(model, data, jp, jr, site)
        jac = np.vstack([jp, jr])
        np.testing.assert_allclose(jac @ data.qacc + arm.jdot_dq, a, atol=1e-6)


def test_jdot_dq_equals_the_derivative_of_the_jacobian():
    arm = ArmModel(ARMS["up6"], np.eye(4))
    rng = np.random.default_rng(24)
    q, dq = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6)
    h = 1e-7
    arm.update(q + h * dq, dq)
    jp = arm.jacobian.copy()
    arm.update(q - h * dq, dq)
    jm = arm.jacobian.copy()
    arm.update(q, dq)
    # the linear part of Jdot*dq of a point is d/dt (J dq); the angular part likewise
    np.testing.assert_allclose(arm.jdot_dq, (jp - jm) @ dq / (2 * h), atol=1e-6)


def test_sensor_wrench_is_turned_into_the_claws_push_on_the_object():
    arm = ArmModel(ARMS["sv3x"], np.eye(4))
    arm.update(np.array([0.0, 0.3, 0.4, 0.0, -0.7, 0.0]), np.zeros(6))
    rot = arm.flange_pose[:3, :3]
    # claw carrying nothing: the sensor feels only the claw's weight -> zero on the object
    g = rot.T @ np.array([0, 0, -9.81 * arm.claw_mass])
    weight_only = np.r_[g, np.cross(arm.claw_com_flange, g)]
    np.testing.assert_allclose(arm.grasp_wrench_from_sensor(weight_only), 0.0, atol=1e-12)
    # an extra 5 N load pulling the claw down at the grasp point: the claw pushes the object up 5 N
    pull = rot.T @ np.array([0, 0, -5.0])
    load = weight_only + np.r_[pull, np.cross(arm.grasp_in_flange, pull)]
    np.testing.assert_allclose(arm.grasp_wrench_from_sensor(load), [0, 0, 5.0, 0, 0, 0], atol=1e-12)


def test_wrong_state_size_is_refused():
    arm = ArmModel(ARMS["up6"], np.eye(4))
    with pytest.raises(ValueError, match="6 entries"):
        arm.update(np.zeros(5), np.zeros(6))
