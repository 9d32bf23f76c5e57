"""Movement decomposer: each arm's grasp-frame setpoint from the object's expected motion.

The object's expected pose T_o^s is applied to each grasp as the rigid motion
that takes the measured object pose T_o there: T_i^s = T_o^s T_o^-1 T_i. Each
arm's motion loop therefore acts on the object's error only (the common mode);
the arms' relative placement, where the stiff grasp turns micrometres into
newtons, is left to the internal-force loop. Likewise each arm's twist
setpoint is the rigid-body field of the object's expected twist plus the
arm's own motion relative to the object (its measured twist minus the
measured object's field at its grasp), so the damping acts on the common
motion only and one arm's velocity noise cannot push against the other.
Accelerations are the rigid-body field of the expected acceleration.
"""

from __future__ import annotations

import numpy as np

from models.so3 import cross, inverse_transform


def rigid_twist(twist: np.ndarray, center: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The twist at `point` of a rigid body moving with `twist` [m/s; rad/s] given at `center`."""
    return np.concatenate([twist[:3] + cross(twist[3:], point - center), twist[3:]])


def decompose(object_pose_s: np.ndarray, object_twist_s: np.ndarray, object_acc_s: np.ndarray,
              object_pose: np.ndarray, object_twist: np.ndarray, grasp_poses: list[np.ndarray],
              grasp_twists: list[np.ndarray], relative_damping: float = 0.0):
    """Per arm: (pose 4x4, twist [m/s; rad/s], acceleration [m/s^2; rad/s^2]) setpoints in the world.

    object_pose/object_twist are the synthesized (measured) object state;
    grasp_poses/grasp_twists the arms' measured grasp frames. relative_damping in [0, 1]: the share of
    each arm's damping that also acts on its motion relative to the object (0 for a stiff grasp, where
    the grasp damps that motion itself; up to 1 for a grasp through contacts, which would bounce).
    """
    correction = object_pose_s @ inverse_transform(object_pose)
    # the 3-vector algebra on Python floats: this runs for every arm every cycle
    cx, cy, cz = object_pose_s[:3, 3].tolist()
    mx, my, mz = object_pose[:3, 3].tolist()
    vsx, vsy, vsz, wsx, wsy, wsz = object_twist_s.tolist()
    vmx, vmy, vmz, wmx, wmy, wmz = object_twist.tolist()
    ax, ay, az, bx, by, bz = object_acc_s.tolist()
    keep = 1.0 - relative_damping
    out = []
    for grasp, grasp_twist in zip(grasp_poses, grasp_twists):
        pose = correction @ grasp
        px, py, pz = pose[:3, 3].tolist()
        rx, ry, rz = px - cx, py - cy, pz - cz
        gx, gy, gz = grasp[:3, 3].tolist()
        qx, qy, qz = gx - mx, gy - my, gz - mz
        tvx, tvy, tvz, twx, twy, twz = grasp_twist.tolist()
        # expected field at the new grasp point, w_s x r, plus the kept share of the arm's motion relative to
        # the measured object, grasp_twist - [v_m + w_m x q; w_m]
        twist = np.array([
            vsx + (wsy * rz - wsz * ry) + keep * (tvx - vmx - (wmy * qz - wmz * qy)),
            vsy + (wsz * rx - wsx * rz) + keep * (tvy - vmy - (wmz * qx - wmx * qz)),
            vsz + (wsx * ry - wsy * rx) + keep * (tvz - vmz - (wmx * qy - wmy * qx)),
            wsx + keep * (twx - wmx), wsy + keep * (twy - wmy), wsz + keep * (twz - wmz),
        ])
        # a + alpha x r + w x (w x r)
        ux, uy, uz = wsy * rz - wsz * ry, wsz * rx - wsx * rz, wsx * ry - wsy * rx
        acc = np.array([
            ax + (by * rz - bz * ry) + (wsy * uz - wsz * uy),
            ay + (bz * rx - bx * rz) + (wsz * ux - wsx * uz),
            az + (bx * ry - by * rx) + (wsx * uy - wsy * ux),
            bx, by, bz,
        ])
        out.append((pose, twist, acc))
    return out
