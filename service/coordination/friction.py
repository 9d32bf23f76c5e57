"""A pad's friction limits on its grasp wrench: an inner pyramid of the Coulomb cone, a minimum normal force,
torsion and tipping, as rows on the wrench in the grasp frame (z the pad's normal into the object), where
they are constant; a world wrench (f, m) is first turned into that frame: rows @ diag(R^T, R^T)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

FRICTION_ROWS = 11
"""Rows of one pad's friction pyramid: minimum normal force, 4 tangential, 2 torsion, 4 tipping."""


@dataclass(frozen=True)
class FrictionSpec:
    """A frictional grasp's pads: Coulomb mu, torsional coefficient [m], pad half-size [m], minimum normal force [N]."""

    mu: float
    torsion: float
    pad_half_size: float
    min_normal: float


@lru_cache(maxsize=16)
def _pyramid(spec: FrictionSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t1, t2, nrm, zero = np.eye(3)[0], np.eye(3)[1], np.eye(3)[2], np.zeros(3)
    mu = spec.mu / np.sqrt(2.0)  # the pyramid inside the cone: each tangent axis within mu / sqrt(2) N
    rows = [np.r_[nrm, zero]]
    lo, hi = [spec.min_normal], [np.inf]
    for t in (t1, t2):
        rows += [np.r_[t - mu * nrm, zero], np.r_[t + mu * nrm, zero]]
        lo += [-np.inf, 0.0]
        hi += [0.0, np.inf]
    for axis, coef in ((nrm, spec.torsion), (t1, spec.pad_half_size), (t2, spec.pad_half_size)):
        rows += [np.r_[-coef * nrm, axis], np.r_[coef * nrm, axis]]
        lo += [-np.inf, 0.0]
        hi += [0.0, np.inf]
    out = np.array(rows), np.array(lo), np.array(hi)
    for a in out:
        a.flags.writeable = False
    return out


def pad_pyramid(spec: FrictionSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows (11 x 6) on the grasp-frame wrench [N, N m], their lower and upper bounds), read-only."""
    return _pyramid(spec)


def pad_rows_in_world(spec: FrictionSpec, rotation: np.ndarray) -> np.ndarray:
    """The pyramid's rows on the world-frame wrench of a grasp frame whose rotation is `rotation`."""
    rows = pad_pyramid(spec)[0]
    rt = rotation.T
    return np.hstack([rows[:, :3] @ rt, rows[:, 3:] @ rt])
