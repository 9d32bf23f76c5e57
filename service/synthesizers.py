"""Movement and force synthesizers: the object's state from the arms' (the inverse of decomposer and distributor)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from models.grasp import grasp_matrix, internal_map, squeeze_directions
from models.so3 import exp, inverse_transform, log


def synthesize_motion(grasp_poses: list[np.ndarray], box_T_grasps: list[np.ndarray],
                      grasp_twists: list[np.ndarray], grasp_T_boxes: list[np.ndarray] | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Object pose (4x4) and twist [m/s; rad/s] (at its centre, world axes) from the arms' grasp frames.

    Each grasp gives a pose of the object through the grasp geometry; the
    positions are averaged and the rotations averaged on SO(3) about the first.
    grasp_T_boxes: the inverses of box_T_grasps, if the caller keeps them.
    """
    n = len(grasp_poses)
    if grasp_T_boxes is None:
        grasp_T_boxes = [inverse_transform(b) for b in box_T_grasps]
    estimates = [pose @ g for pose, g in zip(grasp_poses, grasp_T_boxes)]
    position = estimates[0][:3, 3].copy()
    r0 = estimates[0][:3, :3]
    mean_rv = np.zeros(3)
    for e in estimates[1:]:
        position += e[:3, 3]
        mean_rv += log(r0.T @ e[:3, :3])
    position /= n
    pose = np.eye(4)
    pose[:3, :3] = r0 @ exp(mean_rv / n)
    pose[:3, 3] = position
    # the twist at the centre: the mean of each grasp's twist moved there (v + w x (c - p)), on floats
    cx, cy, cz = position.tolist()
    vx = vy = vz = wx = wy = wz = 0.0
    for t, g in zip(grasp_twists, grasp_poses):
        tvx, tvy, tvz, twx, twy, twz = t.tolist()
        px, py, pz = g[:3, 3].tolist()
        dx, dy, dz = cx - px, cy - py, cz - pz
        vx += tvx + (twy * dz - twz * dy)
        vy += tvy + (twz * dx - twx * dz)
        vz += tvz + (twx * dy - twy * dx)
        wx, wy, wz = wx + twx, wy + twy, wz + twz
    return pose, np.array([vx / n, vy / n, vz / n, wx / n, wy / n, wz / n])


@lru_cache(maxsize=8)
def _internal_map(n_arms: int) -> np.ndarray:
    return internal_map(n_arms)


def synthesize_forces(grasp_points: np.ndarray, center: np.ndarray, grasp_wrenches: np.ndarray):
    """Object wrench W F_C [N; N m] at `center`, the pairs' internal wrenches E# F_C, and their squeezes [N]."""
    stacked = grasp_wrenches.ravel()
    object_wrench = grasp_matrix(grasp_points, center) @ stacked
    internal = _internal_map(len(grasp_points)) @ stacked
    e = squeeze_directions(grasp_points)
    squeezes = np.einsum("kj,kj->k", internal.reshape(-1, 6)[:, :3], e)
    return object_wrench, internal, squeezes
