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
from clients.robot.arm_model import TERMS, ArmModel
from clients.robot.pinocchio_graph import terms_function
from service.codegen.layout import Layout
from service.codegen.symbolic import SX, Compiled, native, pose_sx, rows_flat, rows_matrix, so3_log
from service.wire.messages import (
    ARM_SETPOINT,
    ARM_SETPOINT_WIRE,
    ARM_STATE,
    ARM_STATE_WIRE,
    ArmSetpoint,
    ArmState,
    setpoint_from_wire_sx,
    state_wire_sx,
)
from service.wire.protocol import LAYOUTS, Kind

_FRAME = LAYOUTS[Kind.SENSOR_FRAME]
READINGS = Layout(((name, _FRAME.sizes[name]) for name in ("q", "dq", "wrench_sensor")), "readings")
"""An arm's own readings, as a sensor frame's body begins: q [rad], dq [rad/s], the wrist sensor's wrench
[N; N m] (its load on the flange, sensor axes)."""
READINGS_IN_FRAME = slice(_FRAME.offset("q"), _FRAME.offset("q") + READINGS.size)
"""Where the READINGS lie in a sensor frame's body (tests/service/codegen/test_layout.py checks it is they)."""
STATE_IN = Layout((("readings", READINGS), ("previous_dq", 6), ("motion_torque", 6)), "state graph input")
"""The state graph's input, Pinocchio in the graph: the readings, the filter's last output [rad/s] and the last
command's motion torques [N m]."""
STATE_TERMS_IN = Layout((("terms", TERMS), ("dq", 6), ("wrench_sensor", 6), ("motion_torque", 6)),
                        "state graph input")
"""The state graph's input where Pinocchio is called from Python: the arm model's terms, the filtered joint
velocities [rad/s], the wrist sensor's wrench [N; N m] and the last command's motion torques [N m]."""
STATE_OUT = Layout((("state", ARM_STATE), ("body", ARM_STATE_WIRE)), "state graph output")
"""The state graph's output: the state (ArmState.vector()) and its ARM_STATE message body; with Pinocchio in
the graph, STATE_OUT_TERMS."""
STATE_OUT_TERMS = STATE_OUT + Layout((("filtered_dq", 6), ("terms", TERMS)))
"""The state graph's output with Pinocchio in it: STATE_OUT, the filtered joint velocities [rad/s] and the arm
model's terms."""
COMMAND_IN = Layout((("setpoint", ARM_SETPOINT_WIRE), ("terms", TERMS), ("twist", 6), ("integral", 6)),
                    "command graph input")
"""The command graph's input: the ARM_SETPOINT body, the arm model's terms, the grasp frame's twist [m/s; rad/s]
and the integral of the pose error [m, rad]."""
COMMAND_OUT = Layout((("torques", 6), ("motion_torque", 6), ("integral", 6), ("saturated", 1)),
                     "command graph output")
"""The command graph's output: the clipped joint torques [N m], the motion torques J^T (M_i F'_mi + C_i) [N m],
the new integral [m, rad], saturated (1 when a torque was clipped, else 0)."""
_READ = READINGS.slices
_OUT_STATE, _OUT_BODY, _OUT_TWIST = STATE_OUT["state"], STATE_OUT["body"], STATE_OUT["state.twist"]
_OUT_FILTERED, _OUT_TERMS = STATE_OUT_TERMS["filtered_dq"], STATE_OUT_TERMS["terms"]
_TORQUES, _MOTION, _INTEGRAL = COMMAND_OUT["torques"], COMMAND_OUT["motion_torque"], COMMAND_OUT["integral"]
_SATURATED_AT = COMMAND_OUT.offset("saturated")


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
        return ArmState.from_vector(out[_OUT_STATE], out[_OUT_BODY])

    def state_body_from(self, readings: np.ndarray) -> np.ndarray:
        """The same state as the ARM_STATE message's body, all a robot controller process sends (no ArmState),
        from the READINGS laid end to end (a sensor frame's body begins so)."""
        return self._update(readings)[_OUT_BODY]

    def _update(self, readings: np.ndarray) -> np.ndarray:
        """The model and the filter updated from the READINGS; the state graph's output, fresh."""
        arm = self.model
        if self.pinocchio_in_graph:
            # the filter, Pinocchio's terms and the state's arithmetic in one compiled call; the first reading
            # after reset() starts the filter (previous = dq)
            out = self._state.evaluate_parts([readings, readings[_READ["dq"]] if self._dq is None else self._dq,
                                              self._motion_torque])[0].copy()  # STATE_IN
            self._dq = out[_OUT_FILTERED]
            arm.take_terms(readings[_READ["q"]], self._dq, out[_OUT_TERMS])
        else:
            dq = readings[_READ["dq"]]
            self._dq = (np.array(dq, dtype=float) if self._dq is None
                        else self._dq + self._velocity_gain * (dq - self._dq))
            arm.update(readings[_READ["q"]], self._dq)
            out = self._state.evaluate_parts([arm.terms, self._dq, readings[_READ["wrench_sensor"]],
                                              self._motion_torque])[0].copy()  # STATE_TERMS_IN
        self._twist = out[_OUT_TWIST]  # the grasp frame's, for the command
        return out

    def state_sx(self, terms: SX, dq: SX, wrench_sensor: SX, motion: SX) -> tuple:
        """The state's arithmetic as a graph, ArmState.vector()'s parts (ARM_STATE): (pose row by row, twist J dq,
        the claw's wrench on the object, J row by row, torque_low, torque_high)."""
        t = TERMS.split(terms)
        pose = pose_sx(t["pose"])
        jacobian = rows_matrix(t["jacobian"], 6, 6)
        wrench = self.model.grasp_wrench_sx(rows_flat(pose[:3, :3]), wrench_sensor)
        return (t["pose"], jacobian @ dq, wrench, t["jacobian"], ca.DM(self._low) - motion,
                ca.DM(self._high) - motion)

    def _compile_state(self) -> Compiled:
        """The state from the arm model's terms (Pinocchio called from Python): STATE_TERMS_IN -> STATE_OUT."""
        packed, parts = STATE_TERMS_IN.sym("packed")
        state = ARM_STATE.vertcat(*self.state_sx(parts["terms"], parts["dq"], parts["wrench_sensor"],
                                                 parts["motion_torque"]))
        return Compiled(native(ca.Function(f"robot_state_{self.model.spec.name}", [packed],
                                           [STATE_OUT.vertcat(state, state_wire_sx(state))])))

    def _compile_state_with_terms(self, terms_of: ca.Function) -> Compiled:
        """The state from the raw readings: STATE_IN -> STATE_OUT_TERMS (the state, its body, the filtered dq and
        the arm model's terms, Pinocchio's, as a graph)."""
        packed, parts = STATE_IN.sym("packed")
        readings, previous = READINGS.split(parts["readings"]), parts["previous_dq"]
        filtered = previous + self._velocity_gain * (readings["dq"] - previous)
        terms = terms_of(readings["q"], filtered)
        state = ARM_STATE.vertcat(*self.state_sx(terms, filtered, readings["wrench_sensor"], parts["motion_torque"]))
        self.state_function = ca.Function(f"robot_state_pinocchio_{self.model.spec.name}", [packed],
                                          [STATE_OUT_TERMS.vertcat(state, state_wire_sx(state), filtered, terms)])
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
        into its rotation in the graph), the model's terms, the twist and the integral: COMMAND_IN -> COMMAND_OUT."""
        packed, parts = COMMAND_IN.sym("packed")
        sp = ARM_SETPOINT.split(setpoint_from_wire_sx(parts["setpoint"]))
        terms = TERMS.split(parts["terms"])
        outs = self.command_sx(pose_sx(sp["pose"]), sp["twist"], sp["acceleration"], sp["wrench"],
                               pose_sx(terms["pose"]), parts["twist"], rows_matrix(terms["jacobian"], 6, 6),
                               terms["jdot_dq"], rows_matrix(terms["mass_matrix"], 6, 6), terms["bias"],
                               parts["integral"])
        self.command_function = ca.Function(f"robot_command_{self.model.spec.name}", [packed],
                                            [COMMAND_OUT.vertcat(*outs)])
        return Compiled(native(self.command_function))

    def command(self, setpoint: ArmSetpoint) -> np.ndarray:
        """Joint torques for this cycle from eqs. (14)-(15); the model was updated by state()."""
        return self.command_wire(setpoint.wire_body())

    def command_wire(self, setpoint: np.ndarray) -> np.ndarray:
        """The same from a setpoint's message body (ARM_SETPOINT_WIRE), as it came."""
        out = self._command.evaluate_parts([setpoint, self.model.terms, self._twist, self.integral])[0].copy()
        self._motion_torque = out[_MOTION]
        self.integral = out[_INTEGRAL]
        self.saturated += int(out[_SATURATED_AT])
        return out[_TORQUES]
