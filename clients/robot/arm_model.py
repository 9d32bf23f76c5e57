"""The robot controller's model of its arm: Pinocchio on the same MJCF the plant simulates.

From q and dq it gives, in the world frame, the grasp-frame pose and twist,
the grasp Jacobian and Jdot*dq, the joint-space mass matrix and bias, and the
operational-space inertia and bias at the grasp frame (the M_i and C_i of the
paper's eq. 15). It also turns the wrist sensor's reading into the wrench the
claw applies to the object, compensating the claw's own weight.
"""

from __future__ import annotations

import os
import tempfile

import casadi as ca
import numpy as np
import pinocchio as pin

from models.arms import GRAVITY, ArmSpec
from models.errors import ModelError
from models.mjcf import arm_mjcf
from service.codegen.layout import Layout
from service.codegen.symbolic import SX, Compiled, native, rotation_sx

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

TERMS = Layout((("pose", 16), ("jacobian", 36), ("jdot_dq", 6), ("mass_matrix", 36), ("bias", 6)), "arm terms")
"""Layout of `ArmModel.terms`, one vector per update: the grasp pose (row by row), its Jacobian (row by row),
Jdot dq [m/s^2; rad/s^2], the joint-space mass matrix [kg m^2] (row by row) and bias [N m]. The robot
controller's graphs read it whole; clients/robot/pinocchio_terms.cpp writes it in this order."""
TERMS_SIZE = TERMS.size
_TERMS_AT = TERMS.slices


def load_pinocchio(spec: ArmSpec) -> pin.Model:
    """Pinocchio model of `spec` from its generated MJCF (Pinocchio reads MJCF from a file)."""
    fd, path = tempfile.mkstemp(suffix=".xml", prefix=f"tandem_{spec.name}_")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(arm_mjcf(spec))
        return pin.buildModelFromMJCF(path)
    finally:
        os.unlink(path)


class ArmModel:
    """Pinocchio model of one arm, mounted at `world_T_base` (4x4); outputs in the world frame.

    Call `update(q, dq)` once per cycle; the properties then hold that state's
    quantities. Units: m, rad, s, kg, N, N m; twists [linear; angular],
    wrenches [force; torque].
    """

    def __init__(self, spec: ArmSpec, world_T_base: np.ndarray, claw_length: float | None = None):
        self.spec = spec
        self.model = load_pinocchio(spec)
        self.data = self.model.createData()
        self.world_T_base = np.array(world_T_base, dtype=float)
        # the mounting goes into the model (joint 1's placement): Pinocchio's world is then the cell's, and
        # every pose, Jacobian and acceleration comes out in world axes with no rotation of ours per cycle
        mount = pin.SE3(self.world_T_base[:3, :3].copy(), self.world_T_base[:3, 3].copy())
        self.model.jointPlacements[1] = mount * self.model.jointPlacements[1]
        self.model.gravity.linear = np.array([0.0, 0.0, -GRAVITY])
        prefix = f"{spec.name}/"
        self.grasp_frame = self.model.getFrameId(f"{prefix}grasp")
        self.flange_frame = self.model.getFrameId(f"{prefix}flange")
        self.torque_limits = np.array(self.model.effortLimit, dtype=float)
        self.lower, self.upper = self.model.lowerPositionLimit.copy(), self.model.upperPositionLimit.copy()
        self.claw_mass = spec.claw.mass
        self.claw_com_flange = np.array([0.0, 0.0, 0.5 * spec.claw.length])
        self.grasp_in_flange = np.array([0.0, 0.0, spec.claw.length if claw_length is None else claw_length])
        self.q = np.zeros(self.model.nq)
        self.dq = np.zeros(self.model.nv)
        if self.model.nv != 6:
            raise ModelError(f"{spec.name}: the controller's layout (TERMS) is for 6 joints, "
                             f"the model has {self.model.nv}")
        self._claw_wrench: Compiled | None = None
        self.terms = np.full(TERMS_SIZE, np.nan)  # until the first update: nothing computed from it is a number
        self._q_shape, self._v_shape = (self.model.nq,), (self.model.nv,)
        # the grasp frame is the flange moved along its z axis: the sensor's axes are the grasp frame's
        frames = self.model.frames
        flange_T_grasp = frames[self.flange_frame].placement.inverse() * frames[self.grasp_frame].placement
        if (self.model.frames[self.flange_frame].parentJoint != self.model.frames[self.grasp_frame].parentJoint
                or not np.allclose(flange_T_grasp.rotation, np.eye(3), atol=1e-12)):
            raise ModelError(f"{spec.name}: the grasp frame must be the flange frame translated, not rotated")
        self._grasp_T_flange = flange_T_grasp.inverse().homogeneous

    def update(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Compute everything for joint angles q [rad] and rates dq [rad/s] (arrays of nq and nv entries).

        The pose, Jacobian, Jdot dq, M and b are views of `terms`, a fresh vector each update (none is overwritten
        later), so callers may keep them; the twist and the operational-space terms are computed on demand.
        """
        if not isinstance(q, np.ndarray) or not isinstance(dq, np.ndarray):
            q, dq = np.asarray(q, dtype=float), np.asarray(dq, dtype=float)
        if q.shape != self._q_shape or dq.shape != self._v_shape:
            raise ModelError(f"q and dq must have {self.model.nq} entries each")
        m, d, frame = self.model, self.data, self.grasp_frame
        # kinematics with dq (and zero joint acceleration, for Jdot dq), joint Jacobians, M and b in one pass
        pin.computeAllTerms(m, d, q, dq)
        # M whole (the model check compares it with MuJoCo's); the Jacobian's ravel is row by row
        self.take_terms(q, dq, np.concatenate((pin.updateFramePlacement(m, d, frame).homogeneous.ravel(),
                                               pin.getFrameJacobian(m, d, frame, _LWA).ravel(),
                                               pin.getFrameClassicalAcceleration(m, d, frame, _LWA).vector,
                                               d.M.ravel(), d.nle)))

    def take_terms(self, q: np.ndarray, dq: np.ndarray, terms: np.ndarray) -> None:
        """The state of `update(q, dq)` from its TERMS vector computed elsewhere (the robot controller's graph
        of Pinocchio's terms); `terms` is kept, not copied."""
        self.q, self.dq, self.terms = q, dq, terms
        self.pose = terms[_TERMS_AT["pose"]].reshape(4, 4)
        self._op = None

    def terms_written(self) -> None:
        """The arrays take_terms was given were written in place with a new state (the robot's C path): what is
        derived from them is computed again when next asked."""
        self._op = None

    @property
    def jacobian(self) -> np.ndarray:
        """Grasp-frame Jacobian, world axes (6 x nv): twist = J dq."""
        return self.terms[_TERMS_AT["jacobian"]].reshape(6, 6)

    @property
    def jdot_dq(self) -> np.ndarray:
        """Grasp-frame classical acceleration at zero joint acceleration, Jdot dq [m/s^2; rad/s^2], world axes."""
        return self.terms[_TERMS_AT["jdot_dq"]]

    @property
    def mass_matrix(self) -> np.ndarray:
        """Joint-space mass matrix M(q) (nv x nv) [kg m^2]."""
        return self.terms[_TERMS_AT["mass_matrix"]].reshape(6, 6)

    @property
    def bias(self) -> np.ndarray:
        """Joint-space bias b(q, dq): Coriolis, centrifugal and gravity torques [N m]."""
        return self.terms[_TERMS_AT["bias"]]

    @property
    def twist(self) -> np.ndarray:
        """Grasp-frame twist J dq [m/s; rad/s], world axes."""
        return self.jacobian @ self.dq

    @property
    def flange_pose(self) -> np.ndarray:
        """Flange frame (DH frame 6) in the world (4x4), as of the last update or take_terms (from the grasp pose:
        the two frames differ by a fixed offset)."""
        return self.pose @ self._grasp_T_flange

    def update_kinematics(self, q: np.ndarray) -> None:
        """Only the poses (pose, flange_pose) for joint angles q [rad]: for evaluating logs, not for control."""
        m, d = self.model, self.data
        pin.framesForwardKinematics(m, d, np.asarray(q, dtype=float))
        self.pose = d.oMf[self.grasp_frame].homogeneous

    def _operational(self) -> tuple[np.ndarray, np.ndarray]:
        if self._op is None:
            minv_jt = np.linalg.solve(self.mass_matrix, self.jacobian.T)
            inertia = np.linalg.inv(self.jacobian @ minv_jt)
            self._op = (inertia, inertia @ (minv_jt.T @ self.bias - self.jdot_dq))
        return self._op

    @property
    def op_inertia(self) -> np.ndarray:
        """Operational-space inertia at the grasp frame, (J M^-1 J^T)^-1 [kg, kg m^2] (computed on demand)."""
        return self._operational()[0]

    @property
    def op_bias(self) -> np.ndarray:
        """Operational-space bias at the grasp frame, Lambda (J M^-1 b - Jdot dq) [N; N m] (on demand)."""
        return self._operational()[1]

    @property
    def position(self) -> np.ndarray:
        """Grasp-frame origin in the world [m]."""
        return self.pose[:3, 3]

    @property
    def rotation(self) -> np.ndarray:
        """Grasp-frame orientation in the world (3x3)."""
        return self.pose[:3, :3]

    def grasp_wrench_sx(self, rotation: SX, wrench_sensor: SX) -> SX:
        """Wrench [N; N m] the claw applies to the object, at the grasp point, world axes, as a graph.

        rotation: the grasp frame's 9 entries row by row (the flange's axes: checked at construction);
        wrench_sensor: the claw's load on the flange in the sensor (flange) frame. The claw is taken as
        static: its weight is removed, its inertial forces are neglected (0.4-0.6 kg at this task's
        accelerations).
        """
        r = rotation_sx(rotation)
        weight = r.T @ ca.DM([0.0, 0.0, -GRAVITY * self.claw_mass])  # the claw's weight in the flange frame
        force = weight - wrench_sensor[:3]
        torque = (ca.cross(ca.DM(self.claw_com_flange), weight) - wrench_sensor[3:]
                  - ca.cross(ca.DM(self.grasp_in_flange), force))
        return ca.vertcat(r @ force, r @ torque)

    def grasp_wrench_from_sensor(self, wrench_sensor: np.ndarray) -> np.ndarray:
        """`grasp_wrench_sx` for the current pose and a sensor reading [N; N m] (a compiled graph)."""
        if self._claw_wrench is None:
            rotation, sensor = SX.sym("rotation", 9), SX.sym("wrench_sensor", 6)
            self._claw_wrench = Compiled(native(ca.Function(
                f"claw_wrench_{self.spec.name}", [rotation, sensor], [self.grasp_wrench_sx(rotation, sensor)])))
        return self._claw_wrench(self.pose[:3, :3], wrench_sensor)[0]

    def torques_for_wrench(self, wrench_world: np.ndarray) -> np.ndarray:
        """Joint torques [N m] that apply `wrench_world` at the grasp frame: J^T F."""
        return self.jacobian.T @ wrench_world


def cell_arm_models(cell) -> list[ArmModel]:
    """One ArmModel per arm of a models.cell.Cell, each mounted where the cell places its base."""
    return [ArmModel(spec, cell.world_T_base(k)) for k, spec in enumerate(cell.specs)]
