"""The load-distribution QP with priorities between the HIC and the internal-force objectives.

Decision variables: the grasp wrenches x = F_C (6N). Objectives:

- HIC:       W x = F_o^d                      (6 rows)
- internal:  A_int x = t                      (the controlled internal components)
- regulariser: x^T Q x, capacity-weighted, always the lowest priority.

Priorities: "hic_first" and "internal_first" are strict (lexicographic, two
QPs: the lower objective is optimised with the higher one's attained value
held as an equality); "weighted" is one QP with weights. Inequalities
l <= C x <= u hold in every stage. When no inequality binds at the
equality-constrained optimum, the QPs are skipped (`fast path`): the answer is
then the exact minimum-norm solution of both objectives, which is what every
mode converges to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from solvers.problem import QPProblem, Solution, kkt_residuals

REGULARISER_WEIGHT = 1e-6
"""Weight of x^T Q x inside a stage: small, so the regulariser acts only where the objectives leave freedom."""

FAST_PATH_MARGIN = 1e-9
"""Relative slack [of each bound's scale] an inequality must keep for the fast path to be taken."""

PRIORITY_MODES = ("hic_first", "internal_first", "weighted")


@dataclass
class DistributionData:
    """One cycle's data. Shapes: W (6, n), A_int (k, n), Q (n,) diagonal, C (m, n)."""

    W: np.ndarray
    wrench_target: np.ndarray
    A_int: np.ndarray
    internal_target: np.ndarray
    Q: np.ndarray
    C: np.ndarray
    l: np.ndarray
    u: np.ndarray
    mode: str = "hic_first"
    weight_hic: float = 1.0
    weight_internal: float = 1.0


@dataclass
class DistributionResult:
    """The answer with what it took: stages solved, iterations, time [us], residuals of both objectives."""

    x: np.ndarray
    status: str  # "fast", "solved", or the failing stage's status
    fast_path: bool
    stages: list[Solution] = field(default_factory=list)
    problems: list[QPProblem] = field(default_factory=list)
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
    """argmin x^T Q x subject to W x = F_o^d and A_int x = t (both attainable: the stacked rows are independent)."""
    rows = np.vstack([data.W, data.A_int])
    rhs = np.concatenate([data.wrench_target, data.internal_target])
    q_inv_rt = rows.T / data.Q[:, None]
    return q_inv_rt @ np.linalg.solve(rows @ q_inv_rt, rhs)


def _fits(data: DistributionData, x: np.ndarray) -> bool:
    cx = data.C @ x
    scale = FAST_PATH_MARGIN * (1.0 + np.abs(np.where(np.isfinite(data.u), data.u, 0.0)))
    return bool(np.all(cx <= data.u - scale) and np.all(cx >= data.l + scale))


def _stage(name: str, rows: np.ndarray, target: np.ndarray, data: DistributionData,
           eq_rows: np.ndarray | None = None, eq_target: np.ndarray | None = None) -> QPProblem:
    h = rows.T @ rows + REGULARISER_WEIGHT * np.diag(data.Q)
    g = -rows.T @ target
    n = data.W.shape[1]
    a = eq_rows if eq_rows is not None else np.zeros((0, n))
    b = eq_target if eq_target is not None else np.zeros(0)
    return QPProblem(h, g, a, b, data.C, data.l, data.u, name=name)


def solve_distribution(data: DistributionData, backend, allow_fast_path: bool = True) -> DistributionResult:
    """Distribute the object wrench and the internal force within the limits, by `data.mode`."""
    if data.mode not in PRIORITY_MODES:
        raise ValueError(f"mode must be one of {PRIORITY_MODES}, got {data.mode!r}")
    if allow_fast_path:
        x = equality_solution(data)
        if np.all(np.isfinite(x)) and _fits(data, x):
            return _finish(DistributionResult(x, "fast", True), data)
    if data.mode == "weighted":
        rows = np.vstack([np.sqrt(data.weight_hic) * data.W, np.sqrt(data.weight_internal) * data.A_int])
        target = np.concatenate([np.sqrt(data.weight_hic) * data.wrench_target,
                                 np.sqrt(data.weight_internal) * data.internal_target])
        problem = _stage("weighted", rows, target, data)
        sol = backend.solve(problem)
        return _finish(DistributionResult(sol.x, "solved" if sol.ok else sol.status, False, [sol], [problem]), data)
    first, second = (
        ((data.W, data.wrench_target), (data.A_int, data.internal_target))
        if data.mode == "hic_first"
        else ((data.A_int, data.internal_target), (data.W, data.wrench_target))
    )
    p1 = _stage(f"{data.mode}_1", first[0], first[1], data)
    s1 = backend.solve(p1)
    if not s1.ok:
        return _finish(DistributionResult(s1.x, s1.status, False, [s1], [p1]), data)
    p2 = _stage(f"{data.mode}_2", second[0], second[1], data, eq_rows=first[0], eq_target=first[0] @ s1.x)
    s2 = backend.solve(p2)
    if not s2.ok:
        # the higher objective's answer still honours the limits: keep it, say the second stage failed
        return _finish(DistributionResult(s1.x, f"stage2_{s2.status}", False, [s1, s2], [p1, p2]), data)
    return _finish(DistributionResult(s2.x, "solved", False, [s1, s2], [p1, p2]), data)


def _finish(result: DistributionResult, data: DistributionData) -> DistributionResult:
    x = result.x
    result.hic_residual = float(np.linalg.norm(data.W @ x - data.wrench_target))
    result.internal_residual = float(np.linalg.norm(data.A_int @ x - data.internal_target))
    return result
