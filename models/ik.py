"""Inverse kinematics on the DH model: place an arm's tool at a pose, within joint limits.

Used to lay out the cell and to check the workspace along a path; the robot
controllers never call it (they work in task space).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from models.dh import DHRow, forward_kinematics, geometric_jacobian
from models.errors import ModelError
from models.so3 import rotation_error


def pose_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """6-vector [position error [m]; rotation error [rad]] of `target` relative to `current` (4x4).

    The rotation part is the log map of R_target R_current^T, in frame-0 axes.
    """
    return np.concatenate([target[:3, 3] - current[:3, 3], rotation_error(target[:3, :3], current[:3, :3])])


def solve_ik(
    rows: tuple[DHRow, ...],
    target: np.ndarray,
    q0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    tool: np.ndarray | None = None,
    tolerance: float = 1e-9,
) -> np.ndarray:
    """Joint angles [rad] within [lower, upper] that put the tool at `target` (4x4 in frame 0).

    Bounded nonlinear least squares (trust-region reflective) on the 6-vector
    pose error, from q0. Raises ModelError if the remaining error's norm
    (m and rad together) exceeds `tolerance`.
    """
    q0 = np.clip(np.asarray(q0, dtype=float), lower + 1e-9, upper - 1e-9)

    def residual(q: np.ndarray) -> np.ndarray:
        return pose_error(target, forward_kinematics(rows, q, tool))

    def jacobian(q: np.ndarray) -> np.ndarray:
        # d(target - current)/dq: minus the geometric Jacobian (exact for the
        # position rows, first order in the error for the rotation rows)
        return -geometric_jacobian(rows, q, tool)

    result = least_squares(
        residual, q0, jac=jacobian, bounds=(lower, upper), method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15,
        max_nfev=300,
    )
    q = result.x
    for _ in range(20):  # Newton polish: the rotation rows above are only first order
        err_vec = residual(q)
        if np.linalg.norm(err_vec) < 1e-13:
            break
        q = np.clip(q + np.linalg.lstsq(geometric_jacobian(rows, q, tool), err_vec, rcond=None)[0], lower, upper)
    err = float(np.linalg.norm(residual(q)))
    if err > tolerance:
        raise ModelError(f"inverse kinematics did not converge: pose error {err:.3g} (m, rad) from this start")
    return q


def joint_margin(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """Smallest distance [rad] from q to a joint limit."""
    return float(np.min(np.minimum(q - lower, upper - q)))


def scaled_condition(jac: np.ndarray, length: float) -> float:
    """Condition number of the 6xn Jacobian with its angular rows scaled by `length` [m].

    The scaling makes rotation and translation commensurate (1 rad at `length`
    counts like `length` metres); infinity at a singularity.
    """
    scaled = jac.copy()
    scaled[3:] *= length
    s = np.linalg.svd(scaled, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else np.inf


def solve_ik_global(
    rows: tuple[DHRow, ...],
    target: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    tool: np.ndarray | None = None,
    seeds: int = 48,
    rng: np.random.Generator | None = None,
    seed_box: tuple[np.ndarray, np.ndarray] | None = None,
    length: float = 0.5,
) -> np.ndarray:
    """Like solve_ik from many starts; returns the best-conditioned solution.

    Starts are drawn from `rng` (seeded with 0 when not given, so the answer is
    repeatable) inside `seed_box` (default: the joint limits). Best means the
    lowest scaled Jacobian condition number among solutions at least
    MIN_MARGIN from every joint limit, or the largest margin if none is.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    low, high = seed_box if seed_box is not None else (lower, upper)
    best, best_key = None, None
    for q0 in rng.uniform(low, high, size=(seeds, len(rows))):
        try:
            q = solve_ik(rows, target, q0, lower, upper, tool)
        except ModelError:
            continue
        margin = joint_margin(q, lower, upper)
        cond = scaled_condition(geometric_jacobian(rows, q, tool), length)
        key = (margin >= MIN_MARGIN, -cond if margin >= MIN_MARGIN else margin)
        if best_key is None or key > best_key:
            best, best_key = q, key
    if best is None:
        raise ModelError(f"no inverse-kinematics solution from {seeds} starts: the pose is out of reach")
    return best


MIN_MARGIN = np.radians(15.0)
"""Joint-limit margin [rad] a layout solution must keep to count as well placed."""
