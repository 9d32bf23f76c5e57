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

import numpy as np
import pinocchio as pin

from models.arms import GRAVITY, ArmSpec
from models.errors import ModelError
from models.mjcf import arm_mjcf

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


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
        self._claw_com = tuple(float(v) for v in self.claw_com_flange)
        self._grasp_point = tuple(float(v) for v in self.grasp_in_flange)
        self._q_shape, self._v_shape = (self.model.nq,), (self.model.nv,)
        # the grasp frame is the flange moved along its z axis: the sensor's axes are the grasp frame's
        flange_T_grasp = self.model.frames[self.flange_frame].placement.inverse() * self.model.frames[self.grasp_frame].placement
        if (self.model.frames[self.flange_frame].parentJoint != self.model.frames[self.grasp_frame].parentJoint
                or not np.allclose(flange_T_grasp.rotation, np.eye(3), atol=1e-12)):
            raise ModelError(f"{spec.name}: the grasp frame must be the flange frame translated, not rotated")

    def update(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Compute everything for joint angles q [rad] and rates dq [rad/s] (arrays of nq and nv entries).

        Every quantity is a fresh array each update (none is overwritten later), so callers may keep them.
        """
        if not isinstance(q, np.ndarray) or not isinstance(dq, np.ndarray):
            q, dq = np.asarray(q, dtype=float), np.asarray(dq, dtype=float)
        if q.shape != self._q_shape or dq.shape != self._v_shape:
            raise ModelError(f"q and dq must have {self.model.nq} entries each")
        self.q, self.dq = q, dq
        m, d = self.model, self.data
        # kinematics with dq (and zero joint acceleration, for Jdot dq), joint Jacobians, M and b in one pass
        pin.computeAllTerms(m, d, q, dq)
        pin.updateFramePlacements(m, d)
        self.mass_matrix = d.M.copy()  # the whole symmetric matrix (the model check compares it)
        self.bias = d.nle.copy()
        self.jacobian = pin.getFrameJacobian(m, d, self.grasp_frame, _LWA)
        self.jdot_dq = pin.getFrameClassicalAcceleration(m, d, self.grasp_frame, _LWA).vector
        self.twist = self.jacobian @ dq
        self.pose = d.oMf[self.grasp_frame].homogeneous
        self._op = None

    @property
    def flange_pose(self) -> np.ndarray:
        """Flange frame (DH frame 6) in the world (4x4), as of the last update (computed on demand)."""
        return self.data.oMf[self.flange_frame].homogeneous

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

    def grasp_wrench_from_sensor(self, wrench_sensor: np.ndarray) -> np.ndarray:
        """Wrench [N; N m] the claw applies to the object, at the grasp point, world axes.

        wrench_sensor is the claw's load on the flange in the sensor (flange)
        frame. The claw is taken as static: its weight is removed, its inertial
        forces are neglected (0.4-0.6 kg at the accelerations of this task).
        """
        # on Python floats: a dozen numpy calls on 3-vectors cost four times the arithmetic; the flange's
        # axes are the grasp frame's (checked at construction)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self.pose[:3, :3].ravel().tolist()
        w0, w1, w2, w3, w4, w5 = wrench_sensor.tolist()
        mg = GRAVITY * self.claw_mass
        gx, gy, gz = -mg * r20, -mg * r21, -mg * r22  # the claw's weight in the flange frame, R^T (0, 0, -m g)
        fx, fy, fz = gx - w0, gy - w1, gz - w2
        cx, cy, cz = self._claw_com
        lx, ly, lz = self._grasp_point
        tx = (cy * gz - cz * gy) - w3 - (ly * fz - lz * fy)  # c x g - sensor torque - l x f
        ty = (cz * gx - cx * gz) - w4 - (lz * fx - lx * fz)
        tz = (cx * gy - cy * gx) - w5 - (lx * fy - ly * fx)
        return np.array([r00 * fx + r01 * fy + r02 * fz, r10 * fx + r11 * fy + r12 * fz, r20 * fx + r21 * fy + r22 * fz,
                         r00 * tx + r01 * ty + r02 * tz, r10 * tx + r11 * ty + r12 * tz, r20 * tx + r21 * ty + r22 * tz])

    def torques_for_wrench(self, wrench_world: np.ndarray) -> np.ndarray:
        """Joint torques [N m] that apply `wrench_world` at the grasp frame: J^T F."""
        return self.jacobian.T @ wrench_world


def cell_arm_models(cell) -> list[ArmModel]:
    """One ArmModel per arm of a models.cell.Cell, each mounted where the cell places its base."""
    return [ArmModel(spec, cell.world_T_base(k)) for k, spec in enumerate(cell.specs)]
