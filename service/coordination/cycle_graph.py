"""The coordination cycle's arithmetic as one compiled function: every block's graph, fused.

From the arms' states, the planner's reference and the blocks' states, one evaluation gives what
the coordination service computes between its inputs and the load distribution's QP: the object's
synthesized state and wrench (synthesizers), F_e (the task's estimator), the HIC's expected motion
and F_o^d, the internal-force PI's target, the fast path's distribution and its verdict, each arm's
motion setpoint (decomposer), and the errors the supervisor watches. Each block's graph is its own
(`step_sx` and friends in its module); this module only wires them, as coordinator.py did call by call.
The planner's reference is in it too (path, time scaling, the stopped task's hold).
One call instead of a few hundred numpy calls: docs/performance.md.
"""

from __future__ import annotations

from typing import NamedTuple

import casadi as ca
import numpy as np

from service.codegen.layout import Layout
from service.codegen.symbolic import Compiled, native, pose_sx, rotation_sx, rows_flat, so3_log
from service.coordination.decomposer import MOTION, decompose_sx
from service.coordination.fast_distribution import fast_distribution_sx
from service.coordination.hic import REFERENCE
from service.coordination.internal_force import measured_internal_sx
from service.coordination.planner import path_sx, time_scaled_sx
from service.coordination.synthesizers import forces_sx, motion_sx
from service.wire.messages import ARM_SETPOINT_WIRE, ARM_STATE, ARM_STATE_WIRE, pose_wire_sx, state_from_wire_sx
from solvers.distribution import FAST_PATH_MARGIN

SCALAR_INPUTS = Layout(((name, 1) for name in ("path_time", "rate", "rate_dot", "ramp", "stopped", "squeeze_desired",
                                               "hold_integral", "internal_kp", "internal_ki", "relative_damping", "dt",
                                               "sample_dt")), "scalar inputs")
"""The packed input's scalars, in order: path time [s], its rate [1] and rate of change [1/s], the squeeze
phase's ramp [1], stopped (0 or 1), the desired squeeze [N], hold the PI's integral (0 or 1), the PI's gains
[1, 1/s], the decomposer's relative damping [1], the time the HIC integrates over [s] (the period, or a
multiple of it when a real-time service skipped ticks, at most max_cycle_ticks of them), and the time since
the last cycle's states [s], all of it, which the F_e estimate differences and integrates over.

The internal-force PI integrates one period per cycle whatever dt is: its gain per second then falls with
the service's rate, which keeps its margin against setpoints that come late (in process, one tick in two
missed and the setpoints two cycles late: 18.4 N and stopped when it integrates over dt, 2.8 N max per
cycle; the HIC needs dt, or the reference falls behind the twist it commands)."""
scalar_inputs = SCALAR_INPUTS.packer()
"""The SCALAR_INPUTS by keyword -> the list CycleGraph.evaluate takes, in their order (Layout.packer)."""


class CycleOutputs(NamedTuple):
    """One cycle's outputs, in the fused function's order: views of one vector (matrices row by row)."""

    pose: np.ndarray  # the object's synthesized pose (16)
    pose_s: np.ndarray  # the HIC's expected motion: pose (16), twist
    twist_s: np.ndarray
    wrench_command: np.ndarray  # F_o^d
    error: np.ndarray
    internal_target: np.ndarray
    integral: np.ndarray  # the internal-force PI's
    estimator_state: np.ndarray
    setpoints: np.ndarray  # per arm: pose (16), twist, acceleration
    setpoint_bodies: np.ndarray  # the ARM_SETPOINT bodies, per arm: position, quaternion, twist, acceleration, and
    # the fast path's grasp wrench (the caller writes the one it distributes)
    x: np.ndarray  # the fast path's grasp wrenches
    scalars: np.ndarray  # SCALAR_OUTPUTS
    logged: np.ndarray  # LOGGED: what only the run's log reads, one view (fewer views made a cycle)

OUTPUTS = CycleOutputs._fields

LOGGED = Layout((("object_twist", 6), ("object_wrench", 6), ("env_estimate", 6), ("ref_position", 3),
                 ("ref_rotation", 9), ("env_command", 6)), "logged")
"""The "logged" output, in order: the object's synthesized twist [m/s; rad/s], W F_C from the sensors and F_e's
estimate [N; N m], the reference position [m] and rotation (row by row), the environment command [N; N m];
then (`logged_layout`) the arms' measured grasp wrenches as they came, grasp_measured (n x 6 row by row)."""


def logged_layout(n: int) -> Layout:
    """The whole "logged" output for n arms: LOGGED, then grasp_measured."""
    return LOGGED + Layout((("grasp_measured", 6 * n),))


LOGGED_SLICES = {**LOGGED.slices, "grasp_measured": slice(LOGGED.size, None)}
"""Each part of the "logged" output: its slice (grasp_measured's runs to the end, whatever the number of arms)."""

SCALAR_OUTPUTS = Layout(((name, 1) for name in ("fits", "hic_residual", "internal_residual", "position_error",
                                                "orientation_error", "internal_error", "squeeze")), "scalar outputs")
"""The "scalars" output, in order: the fast path's verdict (0 or 1) and residuals [N, N m], the errors the
supervisor watches [m, rad, N], the first pair's measured squeeze [N]."""


def input_layout(n: int, estimator_size: int) -> Layout:
    """The fused function's packed input for n arms, in CycleGraph.evaluate's order: each arm's ARM_STATE body,
    the SCALAR_INPUTS, the stopped task's hold pose (row by row), the plan's origin [m] and rotation (row by
    row), the HIC's expected pose and twist, the F_e estimator's state and the internal-force PI's integral."""
    return Layout((*((f"arms[{k}]", ARM_STATE_WIRE) for k in range(n)), ("scalars", SCALAR_INPUTS), ("hold_pose", 16),
                   ("plan_origin", 3), ("plan_rotation", 9), ("pose_s", 16), ("twist_s", 6),
                   ("estimator_state", estimator_size), ("integral", 4 * (n - 1))), f"cycle input for {n} arms")


def output_layout(n: int, estimator_size: int) -> Layout:
    """The fused function's one output for n arms: CycleOutputs' fields end to end (their sizes there)."""
    k = 4 * (n - 1)
    sizes = {"pose": 16, "pose_s": 16, "twist_s": 6, "wrench_command": 6, "error": 6, "internal_target": k,
             "integral": k, "estimator_state": estimator_size, "setpoints": MOTION.size * n,
             "setpoint_bodies": ARM_SETPOINT_WIRE.size * n, "x": 6 * n, "scalars": SCALAR_OUTPUTS,
             "logged": logged_layout(n)}
    return Layout(((name, sizes[name]) for name in OUTPUTS), f"cycle output for {n} arms")


class CycleGraph:
    """The fused cycle of a CoordinationService (its blocks, grasps and distributor), compiled once."""

    def __init__(self, service):
        n = service.n
        self.n = n
        self.estimator_size = service.estimator.state_size
        self.inputs, self.outputs = input_layout(n, self.estimator_size), output_layout(n, self.estimator_size)
        self.size = self.inputs.size
        packed, parts = self.inputs.sym("packed")
        # each arm's state as it travels (the ARM_STATE body), in ArmState.vector()'s layout from here on
        arms = [ARM_STATE.split(state_from_wire_sx(parts[f"arms[{k}]"])) for k in range(n)]
        grasp_poses = [pose_sx(a["pose"]) for a in arms]
        grasp_twists = [a["twist"] for a in arms]
        wrenches = [a["wrench"] for a in arms]
        torque_maps = [ca.reshape(a["torque_map"], 6, 6) for a in arms]
        lows, highs = [a["torque_low"] for a in arms], [a["torque_high"] for a in arms]
        points = [g[:3, 3] for g in grasp_poses]

        # the reference: the planner's path at path time, time-scaled (pause, resume), or the stopped task's hold
        scalar = SCALAR_INPUTS.split(parts["scalars"])
        path_time, rate, rate_dot, ramp = scalar["path_time"], scalar["rate"], scalar["rate_dot"], scalar["ramp"]
        offset, velocity, acceleration = path_sx(service.moves, path_time)
        velocity, acceleration = time_scaled_sx(velocity, acceleration, rate, rate_dot)
        hold = pose_sx(parts["hold_pose"])
        is_stopped = scalar["stopped"] >= 1
        ref_position = ca.if_else(is_stopped, hold[:3, 3], parts["plan_origin"] + offset)
        ref_rotation = ca.if_else(is_stopped, hold[:3, :3], rotation_sx(parts["plan_rotation"]))
        velocity = ca.if_else(is_stopped, ca.SX.zeros(3), velocity)
        acceleration = ca.if_else(is_stopped, ca.SX.zeros(3), acceleration)
        env_command = ramp * ca.DM(np.asarray(service.task.env_force, dtype=float))
        reference = REFERENCE.vertcat(position=ref_position, velocity=velocity, acceleration=acceleration,
                                      rotation=rows_flat(ref_rotation), angular_velocity=ca.SX.zeros(3),
                                      angular_acceleration=ca.SX.zeros(3), env_force=env_command)

        grasp_T_boxes = [ca.DM(g) for g in service._grasp_T_boxes]
        pose, twist = motion_sx(grasp_poses, grasp_T_boxes, grasp_twists)
        center, rotation = pose[:3, 3], pose[:3, :3]
        object_wrench, internal, squeezes = forces_sx(points, center, wrenches)
        pose6 = ca.vertcat(center, so3_log(rotation @ rotation_sx(parts["plan_rotation"]).T))
        dt = scalar["dt"]
        env_estimate, estimator_state = service.estimator.step_sx(parts["estimator_state"], pose6, twist, rotation,
                                                                  object_wrench, scalar["sample_dt"])
        pose_s, twist_s, acc_s, wrench, error = service.hic.step_sx(reference, pose, twist, env_estimate,
                                                                    pose_sx(parts["pose_s"]), parts["twist_s"], dt)
        squeeze_desired = scalar["squeeze_desired"]
        desired = ca.vertcat(*[ca.vertcat(squeeze_desired, ca.SX.zeros(3)) for _ in range(n - 1)])
        internal_target, integral = service.internal.command_sx(
            parts["integral"], desired, measured_internal_sx(internal, squeezes), scalar["hold_integral"],
            ca.vertcat(scalar["internal_kp"], scalar["internal_ki"]))
        dist = service.distributor
        if dist.allow_fast_path and dist.friction is None:
            x, fits, r_hic, r_int = fast_distribution_sx(points, center, wrench, internal_target, torque_maps, lows,
                                                         highs, dist.Q, np.array(dist._capacity_flat), FAST_PATH_MARGIN)
        else:  # the distributor never takes the fast path (friction pyramids, or turned off): not computed
            x, fits, r_hic, r_int = ca.SX.zeros(6 * n), 0.0, 0.0, 0.0
        setpoints = decompose_sx(pose_s, twist_s, acc_s, pose, twist, grasp_poses, grasp_twists,
                                 scalar["relative_damping"])
        selected = ca.DM(np.asarray(service.task.selection, dtype=float)) * error  # position directions only
        scalars = SCALAR_OUTPUTS.vertcat(fits=fits, hic_residual=r_hic, internal_residual=r_int,
                                         position_error=ca.norm_2(selected[:3]),
                                         orientation_error=ca.norm_2(selected[3:]),
                                         internal_error=ca.mmax(ca.fabs(squeezes - squeeze_desired)),
                                         squeeze=squeezes[0])
        logged = self.outputs.part("logged").vertcat(
            object_twist=twist, object_wrench=object_wrench, env_estimate=env_estimate, ref_position=ref_position,
            ref_rotation=rows_flat(ref_rotation), env_command=env_command, grasp_measured=ca.vertcat(*wrenches))
        grasp_wrenches = Layout.repeat("x", 6, n).cut(x)
        out = self.outputs.vertcat(
            pose=rows_flat(pose), pose_s=rows_flat(pose_s), twist_s=twist_s, wrench_command=wrench, error=error,
            internal_target=internal_target, integral=integral, estimator_state=estimator_state,
            setpoints=ca.vertcat(*[MOTION.vertcat(rows_flat(p), t, a) for p, t, a in setpoints]),
            setpoint_bodies=ca.vertcat(*[ARM_SETPOINT_WIRE.vertcat(pose_wire_sx(p), t, a, f)
                                         for (p, t, a), f in zip(setpoints, grasp_wrenches)]),
            x=x, scalars=scalars, logged=logged)
        # one output vector: one copy per cycle, each output a view of it (taken in one call)
        self._views = self.outputs.cut
        self.compiled = Compiled(native(ca.Function("coordination_cycle", [packed], [out])))

    def evaluate(self, bodies: list[np.ndarray], scalars: list[float], hold_pose: np.ndarray, plan_origin: np.ndarray,
                 plan_rotation: np.ndarray, pose_s: np.ndarray, twist_s: np.ndarray, estimator_state: np.ndarray,
                 integral: np.ndarray) -> CycleOutputs:
        """One cycle's outputs: views of one fresh vector, the caller's to keep.

        bodies: the arms' states as ARM_STATE message bodies (ArmState.wire_body(); a robot controller's state
        carries its own, and a service process receives them so); scalars: the SCALAR_INPUTS' values (as
        `scalar_inputs` gives them);
        hold_pose: the stopped task's (4x4).
        """
        flat = self.compiled.evaluate_parts([*bodies, np.array(scalars), hold_pose.ravel(),
                                             plan_origin, plan_rotation.ravel(), pose_s.ravel(), twist_s,
                                             estimator_state, integral])[0].copy()
        return CycleOutputs._make(self._views(flat))
