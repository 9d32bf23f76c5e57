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

from functools import lru_cache

import casadi as ca
import numpy as np

from models.so3 import cross as cross_np
from service.codegen.layout import Layout
from service.codegen.symbolic import Compiled, cross, inverse_pose, pose_sx, rows_flat

MOTION = Layout((("pose", 16), ("twist", 6), ("acceleration", 6)), "arm motion")
"""One arm's motion setpoint as the graphs give it: the grasp frame's pose row by row, twist [m/s; rad/s] and
acceleration [m/s^2; rad/s^2]."""


def rigid_twist(twist: np.ndarray, center: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The twist at `point` of a rigid body moving with `twist` [m/s; rad/s] given at `center`."""
    return np.concatenate([twist[:3] + cross_np(twist[3:], point - center), twist[3:]])


def decompose_sx(object_pose_s, object_twist_s, object_acc_s, object_pose, object_twist, grasp_poses: list,
                 grasp_twists: list, relative_damping) -> list[tuple]:
    """Per arm: (pose 4x4, twist [m/s; rad/s], acceleration [m/s^2; rad/s^2]) setpoints in the world, as graphs.

    object_pose/object_twist are the synthesized (measured) object state;
    grasp_poses/grasp_twists the arms' measured grasp frames. relative_damping in [0, 1]: the share of
    each arm's damping that also acts on its motion relative to the object (0 for a stiff grasp, where
    the grasp damps that motion itself; up to 1 for a grasp through contacts, which would bounce).
    """
    correction = object_pose_s @ inverse_pose(object_pose)
    center_s, center = object_pose_s[:3, 3], object_pose[:3, 3]
    v_s, w_s = object_twist_s[:3], object_twist_s[3:]
    v_m, w_m = object_twist[:3], object_twist[3:]
    a_s, alpha_s = object_acc_s[:3], object_acc_s[3:]
    keep = 1.0 - relative_damping
    out = []
    for grasp, grasp_twist in zip(grasp_poses, grasp_twists):
        pose = correction @ grasp
        r = pose[:3, 3] - center_s
        q = grasp[:3, 3] - center
        # the expected field at the new grasp point, plus the kept share of the arm's motion relative to the
        # measured object, grasp_twist - [v_m + w_m x q; w_m]
        twist = ca.vertcat(v_s + cross(w_s, r) + keep * (grasp_twist[:3] - v_m - cross(w_m, q)),
                           w_s + keep * (grasp_twist[3:] - w_m))
        acc = ca.vertcat(a_s + cross(alpha_s, r) + cross(w_s, cross(w_s, r)), alpha_s)  # a + alpha x r + w x (w x r)
        out.append((pose, twist, acc))
    return out


@lru_cache(maxsize=8)
def _decompose(n: int) -> Compiled:
    sym = ca.SX.sym
    pose_s, twist_s, acc_s = sym("pose_s", 16), sym("twist_s", 6), sym("acc_s", 6)
    pose, twist = sym("pose", 16), sym("twist", 6)
    poses, twists = Layout.repeat("grasp_poses", 16, n), Layout.repeat("grasp_twists", 6, n)
    grasps, grasp_twists = sym("grasp_poses", poses.size), sym("grasp_twists", twists.size)
    damping = sym("relative_damping")
    arms = decompose_sx(pose_sx(pose_s), twist_s, acc_s, pose_sx(pose), twist,
                        [pose_sx(g) for g in poses.cut(grasps)], list(twists.cut(grasp_twists)), damping)
    outs = [ca.vertcat(*[MOTION.vertcat(rows_flat(p), t, a) for p, t, a in arms])]
    inputs = [pose_s, twist_s, acc_s, pose, twist, grasps, grasp_twists, damping]
    return Compiled(ca.Function("decompose", inputs, outs))


def decompose(object_pose_s: np.ndarray, object_twist_s: np.ndarray, object_acc_s: np.ndarray,
              object_pose: np.ndarray, object_twist: np.ndarray, grasp_poses: list[np.ndarray],
              grasp_twists: list[np.ndarray], relative_damping: float = 0.0):
    """decompose_sx on numpy arrays: per arm (pose 4x4, twist, acceleration)."""
    n = len(grasp_poses)
    (flat,) = _decompose(n)(object_pose_s, object_twist_s, object_acc_s, object_pose, object_twist,
                            np.concatenate([np.ravel(g) for g in grasp_poses]), np.concatenate(grasp_twists),
                            np.array([relative_damping]))
    return [(pose.reshape(4, 4), twist.copy(), acc.copy())
            for pose, twist, acc in map(MOTION.cut, flat.reshape(n, MOTION.size))]
