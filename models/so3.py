"""Rotations: the SO(3) log and exp maps that every orientation error in tandem goes through."""

from __future__ import annotations

import math

import numpy as np


def log(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] (axis times angle) of a rotation matrix; exact near 0 and near pi.

    Written on Python floats: this runs several times per 1 ms cycle, and numpy's per-call cost on
    3x3 matrices is larger than the arithmetic.
    """
    r = rotation.ravel().tolist()
    cos = min(1.0, max(-1.0, 0.5 * (r[0] + r[4] + r[8] - 1.0)))
    angle = math.acos(cos)
    sx, sy, sz = r[7] - r[5], r[2] - r[6], r[3] - r[1]
    if angle < 1e-9:
        return np.array([0.5 * sx, 0.5 * sy, 0.5 * sz])
    if math.pi - angle < 1e-6:
        col = int(np.argmax(np.diag(rotation)))
        axis = (rotation[:, col] + np.eye(3)[:, col]) / np.sqrt(2.0 * (1.0 + rotation[col, col]))
        return angle * axis
    k = angle / (2.0 * math.sin(angle))
    return np.array([k * sx, k * sy, k * sz])


def exp(rotation_vector: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector [rad] (Rodrigues), on Python floats like log."""
    x, y, z = (float(v) for v in rotation_vector)
    angle2 = x * x + y * y + z * z
    if angle2 < 1e-18:
        a, b = 1.0, 0.5
    else:
        angle = math.sqrt(angle2)
        a, b = math.sin(angle) / angle, (1.0 - math.cos(angle)) / angle2
    # R = I + a K + b K^2, K = [v]x, K^2 = v v^T - |v|^2 I
    return np.array([
        [1.0 + b * (x * x - angle2), b * x * y - a * z, b * x * z + a * y],
        [b * x * y + a * z, 1.0 + b * (y * y - angle2), b * y * z - a * x],
        [b * x * z - a * y, b * y * z + a * x, 1.0 + b * (z * z - angle2)],
    ])


def rotation_error(desired: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """Orientation error [rad], world axes: log(R_desired R_actual^T)."""
    return log(desired @ actual.T)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors; numpy's general cross costs tens of microseconds per call, this about one."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def inverse_transform(pose: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform: [R^T, -R^T p] (exact, and cheaper than a general inverse)."""
    out = np.empty((4, 4))
    rt = pose[:3, :3].T
    out[:3, :3] = rt
    out[:3, 3] = -(rt @ pose[:3, 3])
    out[3] = _LAST_ROW
    return out


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def quaternion_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] of a rotation matrix, w >= 0 (Shepperd: the largest diagonal term first).

    On Python floats, like log and exp: it runs for every pose sent on the wire.
    """
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = np.ravel(rotation).tolist()
    trace = r00 + r11 + r22
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    scale = (-1.0 if q[0] < 0.0 else 1.0) / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array([scale * c for c in q])


def matrix_from_quaternion(quaternion: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion [w, x, y, z] (normalised first)."""
    return np.array(_rotation_rows(quaternion))


def _rotation_rows(quaternion) -> list[list[float]]:
    w, x, y, z = np.ravel(quaternion).tolist()
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w * n, x * n, y * n, z * n
    return [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
