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
    center, measured_center = object_pose_s[:3, 3], object_pose[:3, 3]
    v_s, w_s = object_twist_s[:3], object_twist_s[3:]
    v_m, w_m = object_twist[:3], object_twist[3:]
    a, alpha = object_acc_s[:3], object_acc_s[3:]
    keep = 1.0 - relative_damping
    out = []
    for grasp, grasp_twist in zip(grasp_poses, grasp_twists):
        pose = correction @ grasp
        r = pose[:3, 3] - center
        twist = np.empty(6)
        # the expected field at the new grasp point, plus the kept share of the arm's motion relative to the
        # measured object: grasp_twist - [v_m + w_m x (p - c_m); w_m]
        twist[:3] = v_s + cross(w_s, r) + keep * (grasp_twist[:3] - v_m - cross(w_m, grasp[:3, 3] - measured_center))
        twist[3:] = w_s + keep * (grasp_twist[3:] - w_m)
        acc = np.empty(6)
        acc[:3] = a + cross(alpha, r) + cross(w_s, cross(w_s, r))
        acc[3:] = alpha
        out.append((pose, twist, acc))
    return out
