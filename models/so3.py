"""Rotations: the SO(3) log and exp maps that every orientation error in tandem goes through."""

from __future__ import annotations

import numpy as np


def log(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] (axis times angle) of a rotation matrix; exact near 0 and near pi."""
    cos = np.clip(0.5 * (np.trace(rotation) - 1.0), -1.0, 1.0)
    angle = np.arccos(cos)
    skew_part = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    if angle < 1e-9:
        return 0.5 * skew_part
    if np.pi - angle < 1e-6:
        col = int(np.argmax(np.diag(rotation)))
        axis = (rotation[:, col] + np.eye(3)[:, col]) / np.sqrt(2.0 * (1.0 + rotation[col, col]))
        return angle * axis
    return angle / (2.0 * np.sin(angle)) * skew_part


def exp(rotation_vector: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector [rad] (Rodrigues)."""
    angle = float(np.linalg.norm(rotation_vector))
    k = np.array(
        [
            [0.0, -rotation_vector[2], rotation_vector[1]],
            [rotation_vector[2], 0.0, -rotation_vector[0]],
            [-rotation_vector[1], rotation_vector[0], 0.0],
        ]
    )
    if angle < 1e-9:
        return np.eye(3) + k + 0.5 * k @ k
    return np.eye(3) + np.sin(angle) / angle * k + (1.0 - np.cos(angle)) / angle**2 * k @ k


def rotation_error(desired: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """Orientation error [rad], world axes: log(R_desired R_actual^T)."""
    return log(desired @ actual.T)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors; numpy's general cross costs tens of microseconds per call, this about one."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
