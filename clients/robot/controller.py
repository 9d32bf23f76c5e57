"""The single-robot layer: each arm's controller, the paper's eqs. (14)-(15), on the Pinocchio arm model.

    F'_mi = ddr_i^s + k_v (dr_i^s - dr_i) + k_p (r_i^s - r_i) + k_i integral(r_i^s - r_i)     (14, plus I)
    F_i   = M_i F'_mi + C_i + F_Ci^d                                                           (15)
    tau_i = J_i^T F_i, clipped to the torque limits

M_i and C_i are the operational-space inertia and bias at the grasp frame;
F_Ci^d (the paper's F_Ei^d + F_Hi^d) is the load distributor's grasp wrench.
The joint velocities are the encoders' readings low-passed (first order,
velocity_cutoff, 35 Hz by default): with the raw readings the velocity noise
keeps the joints crossing zero velocity, where the plant's joint friction
reverses, and each reversal is a spike of internal force (docs/experiment.md).
The integral term removes the steady error that the model mismatch leaves
(link masses, unmodelled joint friction); it acts on the object's common
motion only, because the decomposer hands each arm the object's error.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from clients.plant.sensors import SensorFrame
from clients.robot.arm_model import TERMS, TERMS_SIZE, ArmModel
from clients.robot.pinocchio_graph import terms_function
from service.codegen.symbolic import SX, Compiled, native, pose_sx, rows_flat, rows_matrix, so3_log
from service.wire.messages import (
    ARM_SETPOINT_WIRE_SIZE,
    ARM_STATE_SIZE,
    ARM_STATE_WIRE_SIZE,
    ArmSetpoint,
    ArmState,
    setpoint_from_wire_sx,
    state_wire_sx,
)

STATE_FILTERED_AT = ARM_STATE_SIZE + ARM_STATE_WIRE_SIZE
"""The state graph's output is the state vector, its message body, then (Pinocchio in the graph) the filtered
joint velocities (6), from here, and the model's terms."""
STATE_IN_PREVIOUS_AT, STATE_IN_MOTION_AT = 18, 24
"""Where the state graph's input (q, dq, wrench_sensor, previous filtered dq, motion torques; 6 each) holds
the filter's last output and the last command's motion torques."""
TWIST_AT = 16
"""Where the grasp frame's twist (6) begins in ArmState.vector()'s layout."""
COMMAND_MOTION_AT, COMMAND_INTEGRAL_AT, COMMAND_SATURATED_AT = 6, 12, 18
"""The command graph's output: clipped torques (6), motion torques (6), integral (6), saturated (0 or 1)."""


class RobotController:
    """One arm: sensor frame -> ArmState for the service; ArmSetpoint (or its message body) -> joint torques [N m]."""

    def __init__(self, index: int, model: ArmModel, period: float, kp: float, kv: float, ki: float,
                 integral_limit: float = 0.002, velocity_cutoff: float = 0.0, pinocchio_in_graph: bool = True):
        self.index = index
        self.model = model
        self.period = period
        self.kp, self.kv, self.ki = kp, kv, ki
        self.integral_limit = integral_limit  # [m or rad] of accumulated error, against windup
        self.integral = np.zeros(6)
        self._motion_torque = np.zeros(model.model.nv)
        self._low, self._high = -model.torque_limits, model.torque_limits.copy()
        self.saturated = 0  # cycles whose torques were clipped
        if not velocity_cutoff >= 0.0:
            raise ValueError(f"velocity_cutoff must be a number >= 0 Hz (0: unfiltered), got {velocity_cutoff}")
        # the share of a new reading the filtered velocity takes each period (exact first-order discretisation)
        self._velocity_gain = 1.0 - np.exp(-2.0 * np.pi * velocity_cutoff * period) if velocity_cutoff > 0.0 else 1.0
        self._dq: np.ndarray | None = None  # the filtered joint velocities [rad/s]
        self._twist = np.zeros(6)  # the grasp frame's, from the last state
        self.state_function: ca.Function | None = None  # the state graph from the raw readings (Pinocchio in it)
        self.command_function: ca.Function | None = None  # (clients/robot/native_frames.py compiles both as one)
        self._command = self._compile_command()
        # Pinocchio's terms inside the state graph (clients/robot/pinocchio_graph.py) where they can be built:
        # the whole state is then one compiled call; else Pinocchio is called from Python first
        terms = terms_function(model.model, model.grasp_frame) if pinocchio_in_graph else None
        self.pinocchio_in_graph = terms is not None
        self._state = self._compile_state() if terms is None else self._compile_state_with_terms(terms)

    def reset(self) -> None:
        self.integral = np.zeros(6)
        self._motion_torque = np.zeros_like(self._motion_torque)
        self.saturated = 0
        self._dq = None
        self._twist = np.zeros(6)

    def state(self, frame: SensorFrame) -> ArmState:
        """Update the model from the cell's sensor frame and report the arm's state (world frame)."""
        k = self.index
        return self.state_from(frame.q[k], frame.dq[k], frame.wrench_sensor[k])

    def state_from(self, q: np.ndarray, dq: np.ndarray, wrench_sensor: np.ndarray) -> ArmState:
        """The same from this arm's own readings: q [rad], dq [rad/s], the wrist sensor's wrench [N; N m]."""
        out = self._update(np.concatenate((q, dq, wrench_sensor)))
        # out is a fresh vector each cycle, so the state may hold views of it: the state's vector, and its
        # message body (what the service's cycle graph reads)
        return ArmState.from_vector(out[:ARM_STATE_SIZE], out[ARM_STATE_SIZE:STATE_FILTERED_AT])

    def state_body_from(self, readings: np.ndarray) -> np.ndarray:
        """The same state as the ARM_STATE message's body, all a robot controller process sends (no ArmState),
        from the readings q, dq, wrench_sensor laid end to end (18 numbers, a sensor frame's body begins so)."""
        return self._update(readings)[ARM_STATE_SIZE:STATE_FILTERED_AT]

    def _update(self, readings: np.ndarray) -> np.ndarray:
        """The model and the filter updated from q, dq, wrench_sensor (18); the state graph's output, fresh."""
        arm = self.model
        if self.pinocchio_in_graph:
            # the filter, Pinocchio's terms and the state's arithmetic in one compiled call; the first reading
            # after reset() starts the filter (previous = dq)
            out = self._state.evaluate_parts([readings, readings[6:12] if self._dq is None else self._dq,
                                              self._motion_torque])[0].copy()
            self._dq = out[STATE_FILTERED_AT : STATE_FILTERED_AT + 6]
            arm.take_terms(readings[:6], self._dq, out[STATE_FILTERED_AT + 6 :])
        else:
            dq = readings[6:12]
            self._dq = (np.array(dq, dtype=float) if self._dq is None
                        else self._dq + self._velocity_gain * (dq - self._dq))
            arm.update(readings[:6], self._dq)
            out = self._state.evaluate_parts([arm.terms, self._dq, readings[12:18], self._motion_torque])[0].copy()
        self._twist = out[TWIST_AT : TWIST_AT + 6]  # the grasp frame's, for the command
        return out

    def state_sx(self, terms: SX, dq: SX, wrench_sensor: SX, motion: SX) -> tuple:
        """The state's arithmetic as a graph, in ArmState.vector()'s layout: (pose row by row, twist J dq, the
        claw's wrench on the object, J row by row, torque_low, torque_high)."""
        pose = pose_sx(terms[TERMS["pose"]])
        jacobian = rows_matrix(terms[TERMS["jacobian"]], 6, 6)
        wrench = self.model.grasp_wrench_sx(rows_flat(pose[:3, :3]), wrench_sensor)
        return (terms[TERMS["pose"]], jacobian @ dq, wrench, terms[TERMS["jacobian"]], ca.DM(self._low) - motion,
                ca.DM(self._high) - motion)

    def _compile_state(self) -> Compiled:
        packed = SX.sym("packed", TERMS_SIZE + 18)
        terms, dq, sensor, motion = (packed[:TERMS_SIZE], packed[TERMS_SIZE : TERMS_SIZE + 6],
                                     packed[TERMS_SIZE + 6 : TERMS_SIZE + 12], packed[TERMS_SIZE + 12 :])
        state = ca.vertcat(*self.state_sx(terms, dq, sensor, motion))
        return Compiled(native(ca.Function(f"robot_state_{self.model.spec.name}", [packed],
                                           [ca.vertcat(state, state_wire_sx(state))])))

    def _compile_state_with_terms(self, terms_of: ca.Function) -> Compiled:
        """The state from the raw readings: (q, dq, sensor, the previous filtered dq, motion torques) -> the
        state graph's outputs, the filtered dq and the arm model's terms (Pinocchio's, as a graph)."""
        packed = SX.sym("packed", 30)
        q, dq, sensor = packed[0:6], packed[6:12], packed[12:STATE_IN_PREVIOUS_AT]
        previous, motion = packed[STATE_IN_PREVIOUS_AT:STATE_IN_MOTION_AT], packed[STATE_IN_MOTION_AT:]
        filtered = previous + self._velocity_gain * (dq - previous)
        terms = terms_of(q, filtered)
        state = ca.vertcat(*self.state_sx(terms, filtered, sensor, motion))
        self.state_function = ca.Function(f"robot_state_pinocchio_{self.model.spec.name}", [packed],
                                          [ca.vertcat(state, state_wire_sx(state), filtered, terms)])
        return Compiled(native(self.state_function))

    def command_sx(self, setpoint_pose, setpoint_twist, setpoint_acc, setpoint_wrench, pose, twist, jacobian, jdot_dq,
                   mass_matrix, bias, integral) -> tuple:
        """Eqs. (14)-(15) as a graph: (clipped torques, motion torques, new integral, saturated (0 or 1)).

        The motion torques J^T (M_i F'_mi + C_i) are M J^-1 (F'_mi - Jdot dq) + b for this square Jacobian:
        one 6x6 solve; where J is singular, damped least squares (1e-9) stands in.
        """
        error = ca.vertcat(setpoint_pose[:3, 3] - pose[:3, 3], so3_log(setpoint_pose[:3, :3] @ pose[:3, :3].T))
        f_prime = setpoint_acc + self.kv * (setpoint_twist - twist) + self.kp * error  # eq. (14)
        if self.ki:
            integral = ca.fmin(ca.fmax(integral + self.period * error, -self.integral_limit), self.integral_limit)
            f_prime = f_prime + self.ki * integral
        rhs = f_prime - jdot_dq
        exact = ca.solve(jacobian, rhs)
        damped = jacobian.T @ ca.solve(jacobian @ jacobian.T + 1e-18 * ca.SX.eye(6), rhs)
        qdd = ca.if_else(ca.mmax(ca.fabs(exact)) < ca.inf, exact, damped)  # a NaN fails the comparison too
        motion = mass_matrix @ qdd + bias  # eq. (15)
        tau = motion + jacobian.T @ setpoint_wrench
        clipped = ca.fmin(ca.fmax(tau, ca.DM(self._low)), ca.DM(self._high))
        return clipped, motion, integral, ca.mmax(ca.fabs(clipped - tau)) > 0

    def _compile_command(self) -> Compiled:
        """Eqs. (14)-(15) from the setpoint as it travels (the ARM_SETPOINT body: the pose's quaternion turned
        into its rotation in the graph), the model's terms, the twist and the integral."""
        packed = SX.sym("packed", ARM_SETPOINT_WIRE_SIZE + TERMS_SIZE + 12)
        setpoint = setpoint_from_wire_sx(packed[:ARM_SETPOINT_WIRE_SIZE])
        sp_pose, sp_twist, sp_acc, sp_wrench = setpoint[:16], setpoint[16:22], setpoint[22:28], setpoint[28:34]
        terms = packed[ARM_SETPOINT_WIRE_SIZE : ARM_SETPOINT_WIRE_SIZE + TERMS_SIZE]
        twist, integral = packed[-12:-6], packed[-6:]
        outs = self.command_sx(pose_sx(sp_pose), sp_twist, sp_acc, sp_wrench, pose_sx(terms[TERMS["pose"]]), twist,
                               rows_matrix(terms[TERMS["jacobian"]], 6, 6), terms[TERMS["jdot_dq"]],
                               rows_matrix(terms[TERMS["mass_matrix"]], 6, 6), terms[TERMS["bias"]], integral)
        self.command_function = ca.Function(f"robot_command_{self.model.spec.name}", [packed], [ca.vertcat(*outs)])
        return Compiled(native(self.command_function))

    def command(self, setpoint: ArmSetpoint) -> np.ndarray:
        """Joint torques for this cycle from eqs. (14)-(15); the model was updated by state()."""
        return self.command_wire(setpoint.wire_body())

    def command_wire(self, setpoint: np.ndarray) -> np.ndarray:
        """The same from a setpoint's message body (ARM_SETPOINT_WIRE_SIZE numbers), as it came."""
        out = self._command.evaluate_parts([setpoint, self.model.terms, self._twist, self.integral])[0].copy()
        self._motion_torque = out[COMMAND_MOTION_AT:COMMAND_INTEGRAL_AT]
        self.integral = out[COMMAND_INTEGRAL_AT:COMMAND_SATURATED_AT]
        self.saturated += int(out[COMMAND_SATURATED_AT])
        return out[:COMMAND_MOTION_AT]
