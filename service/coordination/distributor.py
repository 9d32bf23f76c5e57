"""Load distributor: the grasp wrenches F_Ci^d from F_o^d and the internal force, within every arm's limits.

Poses the QP of solvers.distribution each cycle from the arms' states:
capacity boxes (the rated payload's weight per force axis, a tenth of a metre
of it per torque axis), the arms' joint-torque headroom, and for a frictional
grasp the friction pyramid with a minimum normal force. The controlled
internal components of each grasp pair are its squeeze (along the line
between the grasps) and its three internal moments; the remaining shear is
the load share, left to the regulariser x^T Q x (Q per arm: 1/payload per force axis, 1/(payload 0.1 m^2)
per torque axis; for the box at rest it gives the UP6 1.61 times the SV3X's lift, not the payloads' 2).

Fallbacks, each flagged and counted: a failed second stage keeps the first
stage's answer (it honours the higher priority within the limits); a failed
first stage repeats the last good answer for at most FALLBACK_HOLD cycles,
then the equality solution clipped to the capacity boxes. Nothing non-finite
ever leaves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.arms import GRAVITY
from models.grasp import grasp_matrix, squeeze_directions
from models.so3 import cross
from service.coordination.fast_distribution import FastDistribution
from service.coordination.friction import FRICTION_ROWS, FrictionSpec, pad_pyramid, pad_rows_in_world
from service.coordination.qp_posing import ARMS, QPPosing
from service.wire.messages import ArmState
from solvers.distribution import (
    FAST_PATH_MARGIN,
    DistributionData,
    DistributionResult,
    equality_solution,
    solve_distribution,
    solve_posed,
)
from solvers.errors import SolverError
from solvers.priority import Priority

_IDENTITY6 = np.eye(6)
_Z, _Y = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])

FALLBACK_HOLD = 50
"""Cycles the last good answer may stand in for failed solves."""

REACHED = 1e-9
"""[N, N m] a higher objective's residual at or below which it counts as met exactly (solve_posed tries that
first the next cycle)."""

TORQUE_LEVER = 0.1
"""[m] capacity torque per newton of capacity force, and the regulariser's torque scale."""


@dataclass
class DistributorCounters:
    solves: int = 0
    fast: int = 0
    failures: int = 0
    fallbacks: int = 0


class LoadDistributor:
    """Builds and solves the distribution QP each cycle; owns the fallback and the counters."""

    def __init__(self, capacities_kg: list[float], backend, friction: FrictionSpec | None = None,
                 allow_fast_path: bool = True):
        self.n = len(capacities_kg)
        self.capacity_force = np.array(capacities_kg) * GRAVITY
        self.backend = backend
        self.friction = friction
        self.allow_fast_path = allow_fast_path
        q = []
        for c in capacities_kg:
            q += [1.0 / c] * 3 + [1.0 / (c * TORQUE_LEVER**2)] * 3
        self.Q = np.array(q)
        self._capacity = [np.r_[[f] * 3, [f * TORQUE_LEVER] * 3] for f in self.capacity_force]
        self._capacity_flat = np.concatenate(self._capacity).tolist()
        self._moment_rows = np.zeros((4 * (self.n - 1), 6 * self.n))  # A_int's rows that do not move
        for k in range(self.n - 1):
            a, b = 6 * k, 6 * k + 6
            self._moment_rows[4 * k + 1 : 4 * k + 4, a + 3 : a + 6] = 0.5 * np.eye(3)
            self._moment_rows[4 * k + 1 : 4 * k + 4, b + 3 : b + 6] = -0.5 * np.eye(3)
        self._fast = FastDistribution(self.n, self.Q, np.array(self._capacity_flat), FAST_PATH_MARGIN)
        # two arms: the QP posed by one compiled call (M^-1 in closed form); more arms: in numpy
        self._posing = (QPPosing(self.Q, np.array(self._capacity_flat), FAST_PATH_MARGIN, friction)
                        if self.n == ARMS else None)
        self.counters = DistributorCounters()
        self.last_good: np.ndarray | None = None
        self._since_good = 0
        self.last_result: DistributionResult | None = None
        self._reached: dict[Priority, bool] = {}  # per strict mode: its higher objective met exactly last time

    def internal_rows(self, grasp_points: np.ndarray) -> np.ndarray:
        """A_int: per neighbouring pair, its squeeze row then its three internal-moment rows."""
        e = squeeze_directions(grasp_points)
        controlled = self._moment_rows.copy()
        for k in range(self.n - 1):
            a, b = 6 * k, 6 * k + 6
            controlled[4 * k, a : a + 3], controlled[4 * k, b : b + 3] = 0.5 * e[k], -0.5 * e[k]
        return controlled

    def free_rows(self, grasp_points: np.ndarray) -> np.ndarray:
        """A_free: per neighbouring pair, its two shear rows (internal force across the grasp line)."""
        e = squeeze_directions(grasp_points)
        free = np.zeros((2 * (self.n - 1), 6 * self.n))
        for k in range(self.n - 1):
            helper = _Z if abs(e[k][2]) < 0.9 else _Y
            across1 = cross(e[k], helper)
            across1 /= np.linalg.norm(across1)
            across2 = cross(e[k], across1)
            a, b = 6 * k, 6 * k + 6
            for j, direction in enumerate((across1, across2)):
                free[2 * k + j, a : a + 3], free[2 * k + j, b : b + 3] = 0.5 * direction, -0.5 * direction
        return free

    def limits(self, states: list[ArmState]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """C and its lower and upper bounds: capacity box, torque headroom, friction pyramid if frictional.

        Rows arm by arm: its 6 capacity rows, its 6 torque rows, then its friction rows.
        """
        n6 = 6 * self.n
        per_arm = 12 + (FRICTION_ROWS if self.friction is not None else 0)
        c = np.zeros((per_arm * self.n, n6))
        lo = np.empty(per_arm * self.n)
        hi = np.empty(per_arm * self.n)
        for i, state in enumerate(states):
            r, cols = per_arm * i, slice(6 * i, 6 * i + 6)
            c[r : r + 6, cols] = _IDENTITY6
            cap = self._capacity[i]
            lo[r : r + 6], hi[r : r + 6] = -cap, cap
            c[r + 6 : r + 12, cols] = state.torque_map
            lo[r + 6 : r + 12], hi[r + 6 : r + 12] = state.torque_low, state.torque_high
            if self.friction is not None:
                _, f_lo, f_hi = pad_pyramid(self.friction)
                c[r + 12 : r + per_arm, cols] = pad_rows_in_world(self.friction, state.pose[:3, :3])
                lo[r + 12 : r + per_arm], hi[r + 12 : r + per_arm] = f_lo, f_hi
        return c, lo, hi

    def distribute(self, states: list[ArmState], center: np.ndarray, wrench_target: np.ndarray,
                   internal_target: np.ndarray, priority: Priority, weights: tuple[float, float] = (1.0, 1.0),
                   secondary: bool = False, fast: tuple | None = None
                   ) -> tuple[np.ndarray, DistributionResult | None, bool]:
        """Grasp wrenches (n x 6) for this cycle, the result behind them, and whether a fallback was used.

        secondary: a second answer in the same cycle (the old priority while priorities blend): it neither
        counts nor becomes the last good answer. fast: the fast path's (x, fits, hic residual, internal
        residual) for these very arguments, when the caller's fused cycle has evaluated it already.
        """
        result = None
        if self.allow_fast_path and self.friction is None:
            # the fast path, compiled, checked without building the limits' matrix: most cycles end here
            x, fits, r_hic, r_int = fast or self._fast(states, center, wrench_target, internal_target)
            if fits:
                result = DistributionResult(x, "fast", True, (), (), r_hic, r_int)  # positional: the cheapest call
                if not secondary:  # most cycles: finite and within every limit, nothing else to decide
                    counters = self.counters
                    counters.solves += 1
                    counters.fast += 1
                    self.last_result = result
                    return self._good(x), result, False
        if result is None and self._posing is not None:  # (x_eq: the equality solution, for the last fallback)
            x_eq, fits, r_hic, r_int, posed = self._posing(states, center, wrench_target, internal_target)
            if fits and self.allow_fast_path:
                result = DistributionResult(x_eq, "fast", True, (), (), r_hic, r_int)
            else:
                try:
                    result = solve_posed(posed, priority, weights, self.backend, self._reached.get(priority, True))
                except SolverError:
                    result = None
                else:
                    higher = result.hic_residual if priority == Priority.HIC_FIRST else result.internal_residual
                    self._reached[priority] = higher <= REACHED  # out of reach: two stages next cycle at once
        elif result is None:
            data = self.problem(states, center, wrench_target, internal_target, priority, weights)
            x_eq = equality_solution(data)
            try:
                result = solve_distribution(data, self.backend, allow_fast_path=self.allow_fast_path)
            except SolverError:
                result = None
        if secondary:
            ok = result is not None and np.all(np.isfinite(result.x))
            fallback = self.last_good if self.last_good is not None else np.zeros(6 * self.n)
            return (result.x if ok else fallback).reshape(self.n, 6).copy(), result, not ok
        self.counters.solves += 1
        self.last_result = result
        if result is not None and result.ok:
            self.counters.fast += int(result.fast_path)
            return self._good(result.x), result, False
        self.counters.failures += 1
        self.counters.fallbacks += 1
        if result is not None and result.status.startswith("stage2_") and np.all(np.isfinite(result.x)):
            return self._good(result.x), result, True
        self._since_good += 1
        if self.last_good is not None and self._since_good <= FALLBACK_HOLD:
            return self.last_good.reshape(self.n, 6).copy(), result, True
        cap = np.concatenate(self._capacity)
        x = np.clip(np.nan_to_num(x_eq, nan=0.0, posinf=0.0, neginf=0.0), -cap, cap)
        return x.reshape(self.n, 6), result, True

    def problem(self, states: list[ArmState], center: np.ndarray, wrench_target: np.ndarray,
                internal_target: np.ndarray, priority: Priority, weights: tuple[float, float] = (1.0, 1.0)
                ) -> DistributionData:
        """The whole QP data of one cycle (what `distribute` solves when the fast path does not hold)."""
        points = np.array([s.pose[:3, 3] for s in states])
        return self._data(points, states, grasp_matrix(points, center), self.internal_rows(points), wrench_target,
                          internal_target, priority, weights)

    def _data(self, points: np.ndarray, states: list[ArmState], W: np.ndarray, a_int: np.ndarray,
              wrench_target: np.ndarray, internal_target: np.ndarray, priority: Priority,
              weights: tuple[float, float]) -> DistributionData:
        c, lo, hi = self.limits(states)
        return DistributionData(
            W=W, wrench_target=wrench_target,
            A_int=a_int, internal_target=internal_target, A_free=self.free_rows(points),
            Q=self.Q, C=c, lower=lo, u=hi, priority=priority, weight_hic=weights[0], weight_internal=weights[1],
        )

    def _good(self, x: np.ndarray) -> np.ndarray:
        """x becomes the last good answer and is returned as n x 6 wrenches: one array, shared (with the
        result's x too), not copied; every reader only reads it."""
        self.last_good = x
        self._since_good = 0
        return x.reshape(self.n, 6)
