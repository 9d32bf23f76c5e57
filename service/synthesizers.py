"""Movement and force synthesizers: the object's state from the arms' (the inverse of decomposer and distributor)."""

from __future__ import annotations

import numpy as np

from models.grasp import grasp_matrix, internal_map, squeeze_directions
from models.so3 import cross, exp, log


def synthesize_motion(grasp_poses: list[np.ndarray], box_T_grasps: list[np.ndarray],
                      grasp_twists: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Object pose (4x4) and twist [m/s; rad/s] (at its centre, world axes) from the arms' grasp frames.

    Each grasp gives a pose of the object through the grasp geometry; the
    positions are averaged and the rotations averaged on SO(3) about the first.
    """
    estimates = [pose @ np.linalg.inv(b) for pose, b in zip(grasp_poses, box_T_grasps)]
    position = np.mean([e[:3, 3] for e in estimates], axis=0)
    r0 = estimates[0][:3, :3]
    mean_rv = np.mean([log(r0.T @ e[:3, :3]) for e in estimates], axis=0)
    pose = np.eye(4)
    pose[:3, :3] = r0 @ exp(mean_rv)
    pose[:3, 3] = position
    omegas = [t[3:] for t in grasp_twists]
    velocity = np.mean([t[:3] + cross(t[3:], position - g[:3, 3]) for t, g in zip(grasp_twists, grasp_poses)], axis=0)
    return pose, np.concatenate([velocity, np.mean(omegas, axis=0)])


def synthesize_forces(grasp_points: np.ndarray, center: np.ndarray, grasp_wrenches: np.ndarray):
    """Object wrench W F_C [N; N m] at `center`, the pairs' internal wrenches E# F_C, and their squeezes [N]."""
    stacked = grasp_wrenches.ravel()
    object_wrench = grasp_matrix(grasp_points, center) @ stacked
    internal = internal_map(len(grasp_points)) @ stacked
    e = squeeze_directions(grasp_points)
    squeezes = np.array([internal[6 * k : 6 * k + 3] @ e[k] for k in range(len(e))])
    return object_wrench, internal, squeezes
