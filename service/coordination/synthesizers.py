"""Movement and force synthesizers: the object's state from the arms' (the inverse of decomposer and distributor).

The equations are CasADi graphs (service.codegen.symbolic): `motion_sx` and `forces_sx` are what the
coordination service fuses into its cycle; `synthesize_motion` and `synthesize_forces` evaluate the
same graphs on numpy arrays.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from models.so3 import inverse_transform
from service.codegen.symbolic import Compiled, cross, pose_sx, rows_flat, so3_exp, so3_log


def motion_sx(grasp_poses: list, grasp_T_boxes: list, grasp_twists: list) -> tuple:
    """Object pose (4x4) and twist [m/s; rad/s] (at its centre, world axes) from the arms' grasp frames.

    Each grasp gives a pose of the object through the grasp geometry; the positions are averaged and
    the rotations averaged on SO(3) about the first.
    """
    n = len(grasp_poses)
    estimates = [pose @ g for pose, g in zip(grasp_poses, grasp_T_boxes)]
    position = sum(e[:3, 3] for e in estimates) / n
    r0 = estimates[0][:3, :3]
    mean_rv = sum((so3_log(r0.T @ e[:3, :3]) for e in estimates[1:]), ca.SX.zeros(3)) / n
    rotation = r0 @ so3_exp(mean_rv)
    # the twist at the centre: the mean of each grasp's twist moved there, v + w x (c - p)
    linear = sum(t[:3] + cross(t[3:], position - g[:3, 3]) for t, g in zip(grasp_twists, grasp_poses)) / n
    angular = sum(t[3:] for t in grasp_twists) / n
    pose = ca.vertcat(ca.horzcat(rotation, position), ca.DM([[0.0, 0.0, 0.0, 1.0]]))
    return pose, ca.vertcat(linear, angular)


def forces_sx(grasp_points: list, center, grasp_wrenches: list) -> tuple:
    """Object wrench W F_C [N; N m] at `center`, the pairs' internal wrenches E# F_C, and their squeezes [N]."""
    force = sum(w[:3] for w in grasp_wrenches)
    torque = sum(w[3:] + cross(p - center, w[:3]) for p, w in zip(grasp_points, grasp_wrenches))
    internal, squeezes = [], []
    for k in range(len(grasp_points) - 1):
        pair = 0.5 * (grasp_wrenches[k] - grasp_wrenches[k + 1])
        d = grasp_points[k + 1] - grasp_points[k]
        internal.append(pair)
        squeezes.append(ca.dot(pair[:3], d) / ca.norm_2(d))
    return ca.vertcat(force, torque), ca.vertcat(*internal), ca.vertcat(*squeezes)


@lru_cache(maxsize=8)
def _motion(n: int) -> Compiled:
    poses, boxes = ca.SX.sym("grasp_poses", 16 * n), ca.SX.sym("grasp_T_boxes", 16 * n)
    twists = ca.SX.sym("twists", 6 * n)
    pose, twist = motion_sx([pose_sx(poses[16 * i : 16 * i + 16]) for i in range(n)],
                            [pose_sx(boxes[16 * i : 16 * i + 16]) for i in range(n)],
                            [twists[6 * i : 6 * i + 6] for i in range(n)])
    return Compiled(ca.Function("synthesize_motion", [poses, boxes, twists], [rows_flat(pose), twist]))


@lru_cache(maxsize=8)
def _forces(n: int) -> Compiled:
    points, center, wrenches = ca.SX.sym("points", 3 * n), ca.SX.sym("center", 3), ca.SX.sym("wrenches", 6 * n)
    outs = forces_sx([points[3 * i : 3 * i + 3] for i in range(n)], center,
                     [wrenches[6 * i : 6 * i + 6] for i in range(n)])
    return Compiled(ca.Function("synthesize_forces", [points, center, wrenches], list(outs)))


def synthesize_motion(grasp_poses: list[np.ndarray], box_T_grasps: list[np.ndarray],
                      grasp_twists: list[np.ndarray], grasp_T_boxes: list[np.ndarray] | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """motion_sx on numpy: (object pose 4x4, twist). grasp_T_boxes: the inverses of box_T_grasps, if kept."""
    if grasp_T_boxes is None:
        grasp_T_boxes = [inverse_transform(b) for b in box_T_grasps]
    pose, twist = _motion(len(grasp_poses))(np.concatenate([np.ravel(p) for p in grasp_poses]),
                                            np.concatenate([np.ravel(g) for g in grasp_T_boxes]),
                                            np.concatenate(grasp_twists))
    return pose.reshape(4, 4), twist


def synthesize_forces(grasp_points: np.ndarray, center: np.ndarray, grasp_wrenches: np.ndarray):
    """forces_sx on numpy: (W F_C (6), E# F_C (6(N-1)), squeezes (N-1)) for points (N x 3), wrenches (N x 6)."""
    return tuple(_forces(len(grasp_points))(grasp_points, center, grasp_wrenches))
