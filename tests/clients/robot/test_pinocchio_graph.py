"""Pinocchio's terms as a CasADi graph: the same numbers as Pinocchio's Python calls, and the controller on it."""

import numpy as np
import pytest

from clients.robot.arm_model import ArmModel
from clients.robot.controller import RobotController
from clients.robot.pinocchio_graph import arm_description, generator, terms_function
from models.arms import ARMS
from service.wire.messages import ArmSetpoint

needs_cxx = pytest.mark.skipif(generator() is None, reason="no generator here (no C++ compiler, TANDEM_NATIVE=0, or "
                                                          "it does not build): the controller calls Pinocchio")
MOUNT = np.array([[0.0, -1.0, 0.0, 0.3], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 0.1], [0.0, 0.0, 0.0, 1.0]])


@needs_cxx
@pytest.mark.parametrize("arm", ["sv3x", "up6"])
def test_graph_terms_equal_pinocchios_for_random_states(arm, rng):
    model = ArmModel(ARMS[arm], MOUNT)
    terms = terms_function(model.model, model.grasp_frame)
    assert terms is not None
    for _ in range(100):
        q, dq = rng.uniform(model.lower, model.upper), rng.normal(scale=2.0, size=6)
        model.update(q, dq)
        graph = np.asarray(terms(q, dq)).ravel()
        # pose, J, Jdot dq, M (with the armature on its diagonal), b: each to rounding
        np.testing.assert_allclose(graph, model.terms, rtol=1e-13, atol=1e-13 * np.abs(model.terms).max())


def test_a_joint_the_generator_does_not_know_gives_no_description():
    import pinocchio as pin

    model = pin.Model()
    model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "slide")
    model.addFrame(pin.Frame("grasp", 1, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    assert arm_description(model, model.getFrameId("grasp")) is None
    assert terms_function(model, model.getFrameId("grasp")) is None


def _controller(in_graph: bool) -> RobotController:
    return RobotController(0, ArmModel(ARMS["sv3x"], MOUNT), 0.001, kp=1600.0, kv=80.0, ki=40.0,
                           velocity_cutoff=35.0, pinocchio_in_graph=in_graph)


@needs_cxx
def test_controller_with_pinocchio_in_its_graph_equals_the_python_calls():
    fused, called = _controller(True), _controller(False)
    assert fused.pinocchio_in_graph and not called.pinocchio_in_graph
    rng = np.random.default_rng(8)
    q = np.array([0.1, 0.5, 0.4, 0.2, -0.6, 0.5])
    for _ in range(200):
        q = q + rng.normal(scale=1e-3, size=6)
        dq, sensor = rng.normal(scale=0.2, size=6), rng.normal(size=6)
        a, b = fused.state_from(q, dq, sensor), called.state_from(q, dq, sensor)
        for name in ("pose", "twist", "wrench", "torque_map", "torque_low", "torque_high"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(fused.model.terms, called.model.terms, rtol=1e-12, atol=1e-12)
        setpoint = ArmSetpoint(a.pose, a.twist + rng.normal(scale=0.01, size=6), rng.normal(size=6), rng.normal(size=6))
        np.testing.assert_allclose(fused.command(setpoint), called.command(setpoint), rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(fused.integral, called.integral, rtol=1e-12, atol=1e-15)
    assert fused.saturated == called.saturated


def test_the_flange_pose_follows_either_path():
    import pinocchio as pin

    controller = _controller(in_graph=True)
    arm = controller.model
    q = np.array([0.3, 0.6, 0.2, -0.4, 0.7, 0.1])
    controller.state_from(q, np.zeros(6), np.zeros(6))
    pin.framesForwardKinematics(arm.model, arm.data, q)
    np.testing.assert_allclose(arm.flange_pose, arm.data.oMf[arm.flange_frame].homogeneous, atol=1e-14)
