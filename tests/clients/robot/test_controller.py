"""The robot controller's joint-velocity filter: a first-order low pass at velocity_cutoff, off at 0."""

import math

import numpy as np
import pytest

from clients.robot.arm_model import ArmModel
from clients.robot.controller import RobotController
from models.arms import ARMS

PERIOD = 0.001


def _controller(cutoff: float) -> RobotController:
    return RobotController(0, ArmModel(ARMS["sv3x"], np.eye(4)), PERIOD, kp=1600.0, kv=80.0, ki=0.0,
                           velocity_cutoff=cutoff)


def _twists_for_velocity_step(controller: RobotController, steps: int) -> tuple[np.ndarray, list[np.ndarray]]:
    q = np.array([0.1, 0.4, 0.3, 0.2, -0.6, 0.5])
    step = np.array([0.2, -0.1, 0.3, 0.0, 0.1, -0.2])  # [rad/s]
    controller.state_from(q, np.zeros(6), np.zeros(6))
    twists = [controller.state_from(q, step, np.zeros(6)).twist for _ in range(steps)]
    return step, twists


@pytest.mark.parametrize("cutoff", [35.0, 100.0])
def test_a_velocity_step_is_followed_at_the_cutoff_time_constant(cutoff):
    controller = _controller(cutoff)
    step, twists = _twists_for_velocity_step(controller, 40)
    a = 1.0 - math.exp(-2.0 * math.pi * cutoff * PERIOD)
    for k, twist in enumerate(twists, start=1):
        expected = (1.0 - (1.0 - a) ** k) * step  # the filtered velocity after k readings of the step
        np.testing.assert_allclose(twist, controller.model.jacobian @ expected, rtol=1e-12, atol=1e-15)
    # after one time constant (1 / (2 pi fc)) it has come 63 % of the way
    tau_steps = int(round(1.0 / (2 * math.pi * cutoff * PERIOD)))
    assert 1.0 - (1.0 - a) ** tau_steps == pytest.approx(1.0 - math.exp(-1.0), abs=0.1)


def test_cutoff_zero_passes_the_readings_and_reset_restarts_the_filter():
    raw = _controller(0.0)
    step, twists = _twists_for_velocity_step(raw, 1)
    np.testing.assert_allclose(twists[0], raw.model.jacobian @ step, rtol=1e-12)
    filtered = _controller(35.0)
    _twists_for_velocity_step(filtered, 5)
    filtered.reset()
    q = np.zeros(6)
    first = filtered.state_from(q, step, np.zeros(6)).twist  # the first reading after reset starts the filter
    np.testing.assert_allclose(first, filtered.model.jacobian @ step, rtol=1e-12)


def test_a_negative_cutoff_is_refused():
    with pytest.raises(ValueError, match="velocity_cutoff"):
        _controller(-1.0)


def _numpy_command(controller, setpoint):
    """Eqs. (14)-(15) on numpy, for comparison with the compiled graph (ki = 0)."""
    from models.so3 import rotation_error

    arm = controller.model
    error = np.r_[setpoint.pose[:3, 3] - arm.pose[:3, 3], rotation_error(setpoint.pose[:3, :3], arm.pose[:3, :3])]
    f_prime = setpoint.acceleration + controller.kv * (setpoint.twist - arm.twist) + controller.kp * error
    qdd = np.linalg.solve(arm.jacobian, f_prime - arm.jdot_dq)
    tau = arm.mass_matrix @ qdd + arm.bias + arm.jacobian.T @ setpoint.wrench
    return np.clip(tau, -arm.torque_limits, arm.torque_limits), tau


def test_compiled_command_is_eqs_14_15_and_counts_saturation():
    from service.wire.messages import ArmSetpoint

    rng = np.random.default_rng(11)
    controller = _controller(0.0)
    for k in range(50):
        q = rng.uniform(-1.0, 1.0, 6) * 0.8
        state = controller.state_from(q, rng.normal(scale=0.05, size=6), rng.normal(size=6))
        pose = state.pose.copy()
        pose[:3, 3] += rng.normal(scale=1e-3, size=3)
        scale = 1.0 if k % 5 else 2000.0  # every fifth cycle asks for more than the motors have
        setpoint = ArmSetpoint(pose, state.twist + rng.normal(scale=0.01, size=6),
                               rng.normal(scale=0.1, size=6) * scale, rng.normal(size=6))
        before = controller.saturated
        expected, unclipped = _numpy_command(controller, setpoint)
        np.testing.assert_allclose(controller.command(setpoint), expected, rtol=1e-9, atol=1e-9)
        assert controller.saturated - before == int(np.any(np.abs(unclipped) > controller.model.torque_limits))
    assert 0 < controller.saturated < 50


def test_a_singular_jacobian_still_gives_finite_torques():
    from service.wire.messages import ArmSetpoint

    controller = _controller(0.0)
    state = controller.state_from(np.zeros(6), np.zeros(6), np.zeros(6))  # q = 0: arm stretched, J singular
    assert np.linalg.matrix_rank(controller.model.jacobian, tol=1e-9) < 6
    tau = controller.command(ArmSetpoint(state.pose, np.zeros(6), np.ones(6), np.zeros(6)))
    assert np.all(np.isfinite(tau))


def test_compiled_state_is_the_arm_models_quantities():
    """The state graph: twist J dq, the claw's wrench, J^T and the headroom left after the motion torques."""
    from service.wire.messages import ArmSetpoint

    rng = np.random.default_rng(5)
    controller = _controller(0.0)
    arm = controller.model
    for _ in range(20):
        q, dq, sensor = rng.uniform(-0.8, 0.8, 6), rng.normal(scale=0.1, size=6), rng.normal(size=6)
        state = controller.state_from(q, dq, sensor)
        np.testing.assert_allclose(state.twist, arm.jacobian @ dq, rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(state.torque_map, arm.jacobian.T)
        np.testing.assert_allclose(state.wrench, arm.grasp_wrench_from_sensor(sensor), rtol=1e-12, atol=1e-12)
        motion = controller._motion_torque
        np.testing.assert_allclose(state.torque_low, -arm.torque_limits - motion, rtol=1e-15)
        np.testing.assert_allclose(state.torque_high, arm.torque_limits - motion, rtol=1e-15)
        controller.command(ArmSetpoint(state.pose, state.twist, rng.normal(size=6), rng.normal(size=6)))
        assert np.any(controller._motion_torque != 0.0)  # the next state's headroom is not the bare limits


def test_the_state_graphs_message_body_is_the_states_wire_conversion():
    """The state graph gives the ARM_STATE body beside the state (all a controller process sends): the numbers
    the state's own conversion gives, and they decode back to the state."""
    from service.wire.messages import ArmState

    rng = np.random.default_rng(8)
    controller = _controller(35.0)
    for _ in range(10):
        q, dq, sensor = rng.uniform(-0.8, 0.8, 6), rng.normal(scale=0.1, size=6), rng.normal(size=6)
        state = controller.state_from(q, dq, sensor)
        converted = ArmState.from_vector(state.vector()).wire_body()  # no body given: converted
        np.testing.assert_allclose(state.wire, converted, rtol=0.0, atol=1e-15)
        np.testing.assert_allclose(ArmState.from_wire_body(state.wire).vector(), state.vector(), rtol=0.0, atol=1e-14)
