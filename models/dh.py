"""Modified (Craig) Denavit-Hartenberg kinematics in plain numpy.

This is the reference the MuJoCo and Pinocchio models are tested against, and
what the cell uses to place the arms (inverse kinematics) before any physics
model exists. Frame i is reached from frame i-1 by
Rot_x(alpha_i) Trans_x(a_i) Rot_z(theta_i) Trans_z(d_i), theta_i = q_i + offset_i.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.errors import ModelError


@dataclass(frozen=True)
class DHRow:
    """One row of a modified DH table: alpha [rad], a [m], d [m], theta offset [rad]."""

    alpha: float
    a: float
    d: float
    theta_offset: float


def rot_x(angle: float) -> np.ndarray:
    """Rotation matrix about x by `angle` [rad]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(angle: float) -> np.ndarray:
    """Rotation matrix about z by `angle` [rad]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def fixed_part(row: DHRow) -> tuple[np.ndarray, np.ndarray]:
    """Position [m] and rotation of frame i in frame i-1 at q_i = 0.

    Rot_z(theta) and Trans_z(d) commute, so the joint rotation can be applied
    last: that is how a MuJoCo body with a hinge about its own z axis is placed.
    """
    r_alpha = rot_x(row.alpha)
    position = np.array([row.a, 0.0, 0.0]) + r_alpha @ np.array([0.0, 0.0, row.d])
    rotation = r_alpha @ rot_z(row.theta_offset)
    return position, rotation


def link_transform(row: DHRow, q: float) -> np.ndarray:
    """Homogeneous transform of frame i in frame i-1 for joint value q [rad]."""
    t = np.eye(4)
    t[:3, :3] = rot_x(row.alpha) @ rot_z(row.theta_offset + q)
    t[:3, 3] = np.array([row.a, 0.0, 0.0]) + rot_x(row.alpha) @ np.array([0.0, 0.0, row.d])
    return t


def frames(rows: tuple[DHRow, ...], q: np.ndarray) -> list[np.ndarray]:
    """Transforms of frames 0..n in frame 0 (frame 0 is the identity)."""
    q = np.asarray(q, dtype=float)
    if q.shape != (len(rows),):
        raise ModelError(f"q must have {len(rows)} joint values, got shape {q.shape}")
    out = [np.eye(4)]
    for row, qi in zip(rows, q):
        out.append(out[-1] @ link_transform(row, qi))
    return out


def forward_kinematics(rows: tuple[DHRow, ...], q: np.ndarray, tool: np.ndarray | None = None) -> np.ndarray:
    """Pose (4x4) of the last frame, or of `tool` (4x4, in the last frame), in frame 0."""
    t = frames(rows, q)[-1]
    return t if tool is None else t @ tool


def geometric_jacobian(rows: tuple[DHRow, ...], q: np.ndarray, tool: np.ndarray | None = None) -> np.ndarray:
    """6xn Jacobian [linear; angular] of the tool point, in frame 0 axes.

    All joints are revolute about their own z axis, through their frame origin.
    """
    fs = frames(rows, q)
    end = fs[-1] if tool is None else fs[-1] @ tool
    p_end = end[:3, 3]
    jac = np.zeros((6, len(rows)))
    for i in range(len(rows)):
        z = fs[i + 1][:3, 2]
        p = fs[i + 1][:3, 3]
        jac[:3, i] = np.cross(z, p_end - p)
        jac[3:, i] = z
    return jac
