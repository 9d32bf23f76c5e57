"""The load-distribution QP with priorities between the HIC and the internal-force objectives.

Decision variables: the grasp wrenches x = F_C (6N). Objectives:

- HIC:       W x = F_o^d                      (6 rows)
- internal:  A_int x = t                      (the controlled internal components)
- load share: A_free x = s                    (the internal components left free, at the values
                                               that minimise x^T Q x, Q = diag(1/c per force axis,
                                               1/(c 0.1 m^2) per torque axis), c an arm's rated
                                               payload [kg])

Q weighs the grasp torques too, so the free shear is not shared in the payloads' ratio: two grasps 130 mm
apart lifting a box at its centre, the UP6 (6 kg) takes 1.61 times what the SV3X (3 kg) does, not 2, as
unequal lifts cost grasp torques (tests/solvers/test_distribution.py).

The three row blocks together, M = [W; A_int; A_free], are square and invertible, so when no limit binds
every mode has the same exact answer: the equality solution (the `fast path`, which skips the QPs when no
inequality binds there).

Where a limit binds, the QPs are posed in the objectives' own coordinates r = M x (each objective is then
a block of r, its target a point, and the limits lower <= C M^-1 r <= u), and x = M^-1 r:

- weighted: one QP, weights on the blocks (the share's SHARE_WEIGHT).
- hic_first and internal_first (solvers.priority) are strict, lexicographic in two QPs. Stage 1: the
  higher objective alone (the lower ones at the backend's `tie_weight` where it needs a definite Hessian).
  Stage 2: the lower
  objective and the share, the higher block held at stage 1's value exactly, by leaving it out of the
  variables: no band, no degenerate rows on top of the active limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.linalg.lapack import dposv

from solvers.backends import DEFINITE_TIE_WEIGHT
from solvers.errors import SolverError
from solvers.priority import Priority
from solvers.problem import QPProblem, Solution, kkt_residuals

SHARE_WEIGHT = 1e-3
"""Weight of the load share, relative to the objective above it in its QP (and to the weighted mode's
objectives)."""

FAST_PATH_MARGIN = 1e-9
"""Relative slack [of each constrained value's scale] an inequality must keep for the fast path."""

SOLVED_PRIORITIES = (Priority.HIC_FIRST, Priority.INTERNAL_FIRST, Priority.WEIGHTED)
"""The priorities a distribution is solved at (switched is the coordinator's choice between the first two)."""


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
    """The answer with what it took: stages solved (their problems in the objectives' coordinates r),
    iterations, time [us], residuals of both objectives."""

    x: np.ndarray
    status: str  # "fast", "solved", or the failing stage's status
    fast_path: bool
    stages: Sequence[Solution] = ()
    problems: Sequence[QPProblem] = ()
    hic_residual: float = 0.0
    internal_residual: float = 0.0
    out_of_reach: Solution | None = None
    """A strict mode's first try, the higher objective met exactly, where the limits made it infeasible."""

    @property
    def ok(self) -> bool:
        return self.status in ("fast", "solved") and math.isfinite(self.x @ self.x)  # x.x: inf or NaN if any entry is

    @property
    def iterations(self) -> int:
        tried = self.out_of_reach.iterations if self.out_of_reach is not None else 0
        return tried + sum(s.iterations for s in self.stages)

    @property
    def solve_time_us(self) -> float:
        tried = self.out_of_reach.solve_time_us if self.out_of_reach is not None else 0.0
        return tried + sum(s.solve_time_us for s in self.stages)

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


def within_limits(data: DistributionData, x: np.ndarray) -> bool:
    """x within every limit with the fast path's margin."""
    cx = data.C @ x
    slack = FAST_PATH_MARGIN * (1.0 + np.abs(cx))
    return bool((cx + slack <= data.u).all() and (cx - slack >= data.lower).all())


@dataclass
class ObjectiveCoordinates:
    """The QP's data in r = M x: x = to_wrenches r; the limits lower <= limit_rows r <= upper (C M^-1, each row
    scaled to unit length with its bounds, so that every backend's tolerance means the same on every row);
    the target of r (F_o^d, t, s), r's blocks in that order; `internal`, the size k of its middle block."""

    to_wrenches: np.ndarray
    limit_rows: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    target: np.ndarray
    internal: int
    direct: dict | None = None
    """Per strict priority, its direct try already posed (stage 2 with the higher block at its target): the
    QP's (-weights * target, rows, lower, upper), or None (solve_posed poses it)."""


def objective_coordinates(data: DistributionData, share_target: np.ndarray) -> ObjectiveCoordinates:
    """M = [W; A_int; A_free] inverted; SolverError if the grasp makes it singular (points together)."""
    m = np.vstack([data.W, data.A_int, data.A_free])
    n, k = m.shape[0], data.A_int.shape[0]
    if m.shape != (n, n):
        raise SolverError(f"the objectives' rows are {m.shape[0]} for {m.shape[1]} variables: not square")
    try:
        to_wrenches = np.linalg.inv(m)
    except np.linalg.LinAlgError as err:
        raise SolverError(f"the objectives' rows are singular (the grasp points coincide?): {err}") from err
    if not np.all(np.isfinite(to_wrenches)):
        raise SolverError("the objectives' rows are singular: their inverse is not finite")
    target = np.concatenate([data.wrench_target, data.internal_target, share_target])
    rows = data.C @ to_wrenches
    scale = 1.0 / np.maximum(np.sqrt(np.einsum("ij,ij->i", rows, rows)), 1e-300)
    return ObjectiveCoordinates(to_wrenches, rows * scale[:, None], data.lower * scale, data.u * scale, target, k)


@lru_cache(maxsize=64)
def _diagonal(weights: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """diag(weights) and an empty equality block, made once per weights (a backend may then tell an unchanged
    Hessian by identity) and shared: never written (writable only for backends whose bindings insist)."""
    return np.diag(weights), np.zeros((0, len(weights))), np.zeros(0)


def solve_distribution(data: DistributionData, backend, allow_fast_path: bool = True) -> DistributionResult:
    """Distribute the object wrench and the internal force within the limits, at `data.priority`."""
    _check_priority(data.priority)
    x_eq = equality_solution(data)
    if allow_fast_path and np.all(np.isfinite(x_eq)) and within_limits(data, x_eq):
        return _finish(DistributionResult(x_eq, "fast", True), data)
    oc = objective_coordinates(data, data.A_free @ x_eq)
    return solve_posed(oc, data.priority, (data.weight_hic, data.weight_internal), backend)


def _check_priority(priority: Priority) -> None:
    if priority not in SOLVED_PRIORITIES:
        raise ValueError(f"priority must be one of {', '.join(SOLVED_PRIORITIES)}, got {str(priority)!r}")


@dataclass(frozen=True)
class _Plan:
    """What a priority's QPs keep from one cycle to the next: each stage's name, Hessian and -weights, and the
    columns of r stage 2 solves for (the higher block taken out)."""

    names: tuple[str, ...]
    hessians: tuple[np.ndarray, ...]
    negative_weights: tuple[np.ndarray, ...]
    first: slice | None = None  # the higher objective's block of r
    rest: slice | np.ndarray | None = None  # stage 2's columns of r


def second_stage_of(n: int, k: int, priority: Priority) -> tuple[slice, slice | np.ndarray, np.ndarray]:
    """A strict priority's higher block of r (n numbers, k internal), the columns of r its second stage
    solves for, and their weights (the lower objective's 1, the share's SHARE_WEIGHT)."""
    hic, internal = slice(0, 6), slice(6, 6 + k)
    first, second = (hic, internal) if priority == Priority.HIC_FIRST else (internal, hic)
    rest = slice(6, n) if priority == Priority.HIC_FIRST else np.r_[0:6, 6 + k : n]
    return first, rest, np.r_[np.ones(second.stop - second.start), np.full(n - 6 - k, SHARE_WEIGHT)]


@lru_cache(maxsize=64)
def _plan(n: int, k: int, priority: Priority, weights: tuple[float, float], tie: float) -> _Plan:
    hic, internal, share = slice(0, 6), slice(6, 6 + k), slice(6 + k, n)
    w = np.empty(n)
    if priority == Priority.WEIGHTED:
        w[hic], w[internal], w[share] = weights[0], weights[1], SHARE_WEIGHT
        return _Plan((str(priority),), (_diagonal(tuple(w.tolist()))[0],), (-w,))
    first, rest, w2 = second_stage_of(n, k, priority)
    w[:], w[first] = tie, 1.0
    hessians = (_diagonal(tuple(w.tolist()))[0], _diagonal(tuple(w2.tolist()))[0])
    return _Plan((f"{priority}_1", f"{priority}_2"), hessians, (-w, -w2), first, rest)


def solve_posed(oc: ObjectiveCoordinates, priority: Priority, weights: tuple[float, float], backend,
                attempt_direct: bool = True) -> DistributionResult:
    """The QPs of `priority` on a distribution posed in the objectives' coordinates (the weighted mode's
    weights: HIC, internal), solved by `backend`; the answer as grasp wrenches with both residuals.

    attempt_direct (strict modes): first try the higher objective met exactly, its block of r at its target,
    which stage 2 alone then decides; where the limits allow that, it is the lexicographic answer in one QP
    (stage 1 could do no better than a zero residual). Where they do not, that QP is infeasible and both
    stages follow. A caller that saw the higher objective out of reach last cycle passes False.
    Stage 2 keeps the limits widened by the backend's primal tolerance: stage 1's own answer, within that
    tolerance of them, is then feasible in stage 2, which can never be infeasible for it."""
    _check_priority(priority)
    g, lo, hi, target = oc.limit_rows, oc.lower, oc.upper, oc.target
    n, k = target.size, oc.internal
    # the lower objectives at the backend's tie weight (0 where it takes a semidefinite Hessian): the higher
    # one then gives up a few times that, relative, to them
    plan = _plan(n, k, priority, tuple(weights), getattr(backend, "tie_weight", DEFINITE_TIE_WEIGHT))
    none, empty = _diagonal((0.0,) * n)[1:]
    p1 = QPProblem(plan.hessians[0], plan.negative_weights[0] * target, none, empty, g, lo, hi, plan.names[0])
    rest = plan.rest
    if plan.first is None:
        s1 = backend.solve(p1)
        return _answer(oc, s1.x, "solved" if s1.ok else s1.status, [s1], [p1], k)
    tried = None
    if attempt_direct:
        posed = None if oc.direct is None else oc.direct.get(priority)
        direct = (_second_stage(plan, oc, target[plan.first], 0.0) if posed is None else
                  QPProblem(plan.hessians[1], posed[0], *_diagonal((0.0,) * posed[0].size)[1:], *posed[1:],
                            plan.names[1]))
        tried = backend.solve(direct)
        if tried.ok:
            r = target.copy()
            r[rest] = tried.x
            return _answer(oc, r, "solved", [tried], [direct], k)
    s1 = backend.solve(p1)
    if not s1.ok:
        return _answer(oc, s1.x, s1.status, [s1], [p1], k, tried)
    r1 = s1.x
    p2 = _second_stage(plan, oc, r1[plan.first], getattr(backend, "primal_tolerance", 1e-6))
    s2 = backend.solve(p2)
    if not s2.ok:
        # the higher objective's answer still honours the limits: keep it, say the second stage failed
        return _answer(oc, r1, f"stage2_{s2.status}", [s1, s2], [p1, p2], k, tried)
    r = r1.copy()
    r[rest] = s2.x
    return _answer(oc, r, "solved", [s1, s2], [p1, p2], k, tried)


def _second_stage(plan: _Plan, oc: ObjectiveCoordinates, held_value: np.ndarray, slack: float) -> QPProblem:
    """Stage 2: the rest of r, the higher block held at `held_value`, the limits widened by `slack`."""
    g, rest = oc.limit_rows, plan.rest
    held = g[:, plan.first] @ held_value
    columns = g[:, rest] if isinstance(rest, slice) else g.take(rest, axis=1)
    none, empty = _diagonal((0.0,) * columns.shape[1])[1:]
    return QPProblem(plan.hessians[1], plan.negative_weights[1] * oc.target[rest], none, empty,
                     np.ascontiguousarray(columns), oc.lower - (held + slack), oc.upper - (held - slack), plan.names[1])


def _answer(oc: ObjectiveCoordinates, r: np.ndarray, status: str, stages: list, problems: list, k: int,
            out_of_reach: Solution | None = None) -> DistributionResult:
    """The result of r: x = M^-1 r, and the residuals read off r's blocks (W x - F_o^d = r_hic - F_o^d)."""
    error = r - oc.target
    e_hic, e_int = error[:6], error[6 : 6 + k]
    return DistributionResult(oc.to_wrenches @ r, status, False, stages, problems, math.sqrt(e_hic @ e_hic),
                              math.sqrt(e_int @ e_int), out_of_reach)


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
