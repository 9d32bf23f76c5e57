"""The load-distribution QP with priorities between the HIC and the internal-force objectives.

Decision variables: the grasp wrenches x = F_C (6N). Objectives:

- HIC:       W x = F_o^d                      (6 rows)
- internal:  A_int x = t                      (the controlled internal components)
- load share: A_free x = s                    (the internal components left free, at the values
                                               that x^T Q x, capacity-weighted, gives them)

The three row blocks together are square and invertible, so when no limit
binds every mode has the same exact answer: the equality solution (the `fast
path`, which skips the QPs when no inequality binds there).

Priorities (solvers.priority): hic_first and internal_first are strict (lexicographic, two
QPs: the lower objective is optimised with the higher one's attained value
held within a band); weighted is one QP with weights. In every stage the
objectives below the stage's own enter with the small weight
SECONDARY_WEIGHT, which keeps each QP well conditioned and breaks ties in the
lower objectives' favour. Inequalities lower <= C x <= u hold in every stage.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dposv

from solvers.priority import Priority
from solvers.problem import QPProblem, Solution, kkt_residuals

SECONDARY_WEIGHT = 1e-3
"""Weight, relative to a stage's own objective, of the objectives below it in that stage."""

FAST_PATH_MARGIN = 1e-9
"""Relative slack [of each constrained value's scale] an inequality must keep for the fast path."""

SOLVED_PRIORITIES = (Priority.HIC_FIRST, Priority.INTERNAL_FIRST, Priority.WEIGHTED)
"""The priorities a distribution is solved at (switched is the coordinator's choice between the first two)."""

PRIORITY_BAND = 1e-6
"""Relative band [N, N m] within which the second stage must keep the first stage's attained values."""


@dataclass
class DistributionData:
    """One cycle's data. Shapes: W (6, n), A_int (k, n), A_free (n - 6 - k, n), Q (n,) diagonal, C (m, n)."""

    W: np.ndarray
    wrench_target: np.ndarray
    A_int: np.ndarray
    internal_target: np.ndarray
    A_free: np.ndarray
    Q: np.ndarray
    C: np.ndarray
    lower: np.ndarray
    u: np.ndarray
    priority: Priority = Priority.HIC_FIRST
    weight_hic: float = 1.0
    weight_internal: float = 1.0


@dataclass
class DistributionResult:
    """The answer with what it took: stages solved, iterations, time [us], residuals of both objectives."""

    x: np.ndarray
    status: str  # "fast", "solved", or the failing stage's status
    fast_path: bool
    stages: Sequence[Solution] = ()
    problems: Sequence[QPProblem] = ()
    hic_residual: float = 0.0
    internal_residual: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status in ("fast", "solved") and bool(np.all(np.isfinite(self.x)))

    @property
    def iterations(self) -> int:
        return sum(s.iterations for s in self.stages)

    @property
    def solve_time_us(self) -> float:
        return sum(s.solve_time_us for s in self.stages)

    def kkt(self) -> list[dict[str, float]]:
        """KKT residuals of every stage's answer."""
        return [kkt_residuals(p, s) for p, s in zip(self.problems, self.stages)]


def equality_solution(data: DistributionData) -> np.ndarray:
    """argmin x^T Q x subject to W x = F_o^d and A_int x = t: the answer when no limit binds.

    It also fixes the load share: A_free of this x is the free components' target.
    """
    return equality_rows_solution(data.W, data.wrench_target, data.A_int, data.internal_target, data.Q)


def equality_rows_solution(W: np.ndarray, wrench_target: np.ndarray, A_int: np.ndarray,
                           internal_target: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """equality_solution from its parts, for a caller that has not built the limits yet."""
    rows = np.vstack([W, A_int])
    rhs = np.concatenate([wrench_target, internal_target])
    q_inv_rt = rows.T / Q[:, None]
    # rows Q^-1 rows^T is symmetric positive definite: LAPACK's Cholesky solve, called directly (numpy's
    # general solve costs five times as much on a 10 x 10 system)
    _, y, info = dposv(rows @ q_inv_rt, rhs)
    if info != 0:
        y = np.linalg.lstsq(rows @ q_inv_rt, rhs, rcond=None)[0]
    return q_inv_rt @ y


def _fits(data: DistributionData, x: np.ndarray) -> bool:
    cx = data.C @ x
    slack = FAST_PATH_MARGIN * (1.0 + np.abs(cx))
    return bool((cx + slack <= data.u).all() and (cx - slack >= data.lower).all())


def _stage(name: str, blocks: list[tuple[np.ndarray, np.ndarray, float]], data: DistributionData,
           keep_rows: np.ndarray | None = None, keep_values: np.ndarray | None = None) -> QPProblem:
    """One stage's QP: minimise sum of weight * |rows x - target|^2 over the blocks, within the limits.

    keep_rows x stays within PRIORITY_BAND of keep_values (the higher stage's attainment): a band rather
    than an equality, since the higher stage's answer often sits on the limits, and an equality there on
    top of the active limits makes the problem degenerate for the solvers.
    """
    n = data.W.shape[1]
    h = np.zeros((n, n))
    g = np.zeros(n)
    for rows, target, weight in blocks:
        h += weight * rows.T @ rows
        g -= weight * rows.T @ target
    c, lo, hi = data.C, data.lower, data.u
    if keep_rows is not None:
        band = PRIORITY_BAND * (1.0 + np.abs(keep_values))
        c = np.vstack([c, keep_rows])
        lo = np.concatenate([lo, keep_values - band])
        hi = np.concatenate([hi, keep_values + band])
    return QPProblem(h, g, np.zeros((0, n)), np.zeros(0), c, lo, hi, name=name)


def solve_distribution(data: DistributionData, backend, allow_fast_path: bool = True) -> DistributionResult:
    """Distribute the object wrench and the internal force within the limits, at `data.priority`."""
    if data.priority not in SOLVED_PRIORITIES:
        raise ValueError(f"priority must be one of {', '.join(SOLVED_PRIORITIES)}, got {str(data.priority)!r}")
    x_eq = equality_solution(data)
    if allow_fast_path and np.all(np.isfinite(x_eq)) and _fits(data, x_eq):
        return _finish(DistributionResult(x_eq, "fast", True), data)
    hic = (data.W, data.wrench_target)
    internal = (data.A_int, data.internal_target)
    share = (data.A_free, data.A_free @ x_eq)
    eps = SECONDARY_WEIGHT
    if data.priority == Priority.WEIGHTED:
        problem = _stage(str(data.priority), [(*hic, data.weight_hic), (*internal, data.weight_internal),
                                              (*share, eps)], data)
        sol = backend.solve(problem)
        return _finish(DistributionResult(sol.x, "solved" if sol.ok else sol.status, False, [sol], [problem]), data)
    first, second = (hic, internal) if data.priority == Priority.HIC_FIRST else (internal, hic)
    p1 = _stage(f"{data.priority}_1", [(*first, 1.0), (*second, eps), (*share, eps * eps)], data)
    s1 = backend.solve(p1)
    if not s1.ok:
        return _finish(DistributionResult(s1.x, s1.status, False, [s1], [p1]), data)
    attained = first[0] @ s1.x
    # the higher objective held in its band, and pulled (eps^2) toward what stage 1 attained: without that pull
    # the Hessian is singular along the higher objective's rows, which DAQP and qrqp cannot take
    p2 = _stage(f"{data.priority}_2", [(*second, 1.0), (*share, eps), (first[0], attained, eps * eps)], data,
                keep_rows=first[0], keep_values=attained)
    s2 = backend.solve(p2)
    if not s2.ok:
        # the higher objective's answer still honours the limits: keep it, say the second stage failed
        return _finish(DistributionResult(s1.x, f"stage2_{s2.status}", False, [s1, s2], [p1, p2]), data)
    return _finish(DistributionResult(s2.x, "solved", False, [s1, s2], [p1, p2]), data)


def _finish(result: DistributionResult, data: DistributionData) -> DistributionResult:
    return with_residuals(result, data.W, data.wrench_target, data.A_int, data.internal_target)


def with_residuals(result: DistributionResult, W: np.ndarray, wrench_target: np.ndarray, A_int: np.ndarray,
                   internal_target: np.ndarray) -> DistributionResult:
    """The result with its residuals |W x - F_o^d| and |A_int x - t| [N, N m] filled in."""
    x = result.x
    r1, r2 = W @ x - wrench_target, A_int @ x - internal_target
    result.hic_residual = math.sqrt(float(r1 @ r1))
    result.internal_residual = math.sqrt(float(r2 @ r2))
    return result
