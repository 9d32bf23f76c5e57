"""A quadratic program and its solution, in one form every backend takes.

    minimize    1/2 x^T H x + g^T x
    subject to  A x = b,  lower <= C x <= u

`Solution` carries the answer with its KKT residuals, so any caller can check
an answer without trusting the backend that produced it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class QPProblem:
    """The data of one QP. A and C may have zero rows."""

    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    b: np.ndarray
    C: np.ndarray
    lower: np.ndarray
    u: np.ndarray
    name: str = "qp"

    @property
    def n(self) -> int:
        return self.H.shape[0]

    @property
    def n_eq(self) -> int:
        return self.A.shape[0]

    @property
    def n_in(self) -> int:
        return self.C.shape[0]


@dataclass
class Solution:
    """A backend's answer: x, multipliers y (equalities) and z (inequalities), status and cost."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    status: str  # "solved", "infeasible", "max_iter", "failed"
    iterations: int
    solve_time_us: float
    backend: str
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Solved, and x finite (x.x is not finite exactly when an entry is not, or x is beyond 1e154)."""
        return self.status == "solved" and math.isfinite(self.x @ self.x)


def kkt_residuals(problem: QPProblem, solution: Solution) -> dict[str, float]:
    """Primal residual (constraint violation), dual residual (stationarity) and complementarity.

    Sign convention of the multipliers (ProxSuite's): H x + g + A^T y + C^T z = 0,
    z > 0 on active upper bounds, z < 0 on active lower bounds.
    """
    x, y, z = solution.x, solution.y, solution.z
    p = problem
    eq = p.A @ x - p.b if p.n_eq else np.zeros(0)
    cx = p.C @ x if p.n_in else np.zeros(0)
    viol = np.maximum(cx - p.u, 0.0) + np.maximum(p.lower - cx, 0.0) if p.n_in else np.zeros(0)
    primal = float(np.max(np.abs(np.concatenate([eq, viol])), initial=0.0))
    grad = p.H @ x + p.g + (p.A.T @ y if p.n_eq else 0.0) + (p.C.T @ z if p.n_in else 0.0)
    dual = float(np.max(np.abs(grad), initial=0.0))
    if p.n_in:
        upper_gap = np.where(np.isfinite(p.u), p.u - cx, 0.0)
        lower_gap = np.where(np.isfinite(p.lower), cx - p.lower, 0.0)
        gaps = np.abs(np.maximum(z, 0.0) * upper_gap) + np.abs(np.minimum(z, 0.0) * lower_gap)
        comp = float(np.max(gaps, initial=0.0))
    else:
        comp = 0.0
    return {"primal": primal, "dual": dual, "complementarity": comp}
