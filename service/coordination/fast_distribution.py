"""The load distributor's fast path as one compiled CasADi function, called once per cycle.

When no limit binds, the distribution is the equality solution (solvers.distribution): argmin x^T Q x
subject to W x = F_o^d and A_int x = t. This module builds, for N arms, one CasADi SX function of the
cycle's data that forms W and A_int from the grasp points, solves for x, checks every capacity and
joint-torque limit with the fast path's margin, and gives both objectives' residuals. Evaluated through
CasADi's buffer interface it is one C call: the same arithmetic as two dozen numpy calls on 6-vectors
costs several times as much (docs/performance.md).

The packed input (`input_layout`), per cycle: the object's centre [m] (3), F_o^d [N; N m] (6), the internal
target t (4 per pair), then arm by arm its state as one vector (ArmState.vector(): the grasp point p_i [m] is
in its pose, the torque map J_i^T column by column, torque_low and torque_high [N m]; its twist and wrench go
unused), then the diagonal of Q (6N) and the capacity box (6N) [N, N m], which stay bound from one call
to the next.
The output is one vector (`output_layout`): x (6N), ok, |W x - F_o^d|, |A_int x - t|.
"""

from __future__ import annotations

import operator
from functools import lru_cache

import casadi as ca
import numpy as np

from service.codegen.layout import Layout
from service.codegen.symbolic import Compiled, native, pose_sx, skew
from service.wire.messages import ARM_STATE, ArmState


def spd_solve(a: ca.SX, b: ca.SX) -> ca.SX:
    """a^-1 b for a symmetric positive definite `a`, by Cholesky written out: a third of the instructions
    of CasADi's symbolic QR. Not positive definite: a square root of a negative number, NaN, and the
    caller's finiteness check fails."""
    n = a.shape[0]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        low[j][j] = ca.sqrt(s)
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = s / low[j][j]
    y = [None] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - low[i][k] * y[k]
        y[i] = s / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - low[k][i] * x[k]
        x[i] = s / low[i][i]
    return ca.vertcat(*x)


def _column(values):
    """Numbers (baked into the graph) or symbols (inputs of it), as a column."""
    return values if isinstance(values, (ca.SX, ca.MX)) else ca.DM(np.asarray(values, dtype=float))


def fast_distribution_sx(points: list, center, wrench_target, internal_target, torque_maps: list, low: list,
                         high: list, q_diag: np.ndarray, capacity: np.ndarray, margin: float) -> tuple:
    """The fast path as a graph: (x (6N), ok (1: finite and within every limit), |W x - F_o^d|, |A_int x - t|).

    points: N 3-vectors; torque_maps: N 6x6 (J_i^T); low, high: N 6-vectors [N m].
    """
    n = len(points)
    eye3, zero3 = ca.SX.eye(3), ca.SX.zeros(3, 3)
    w = ca.horzcat(*[ca.vertcat(ca.horzcat(eye3, zero3), ca.horzcat(skew(p - center), eye3)) for p in points])
    a_int = ca.SX.zeros(4 * (n - 1), 6 * n)
    for k in range(n - 1):
        d = points[k + 1] - points[k]
        e = d / ca.norm_2(d)
        a, b = 6 * k, 6 * k + 6
        a_int[4 * k, a : a + 3], a_int[4 * k, b : b + 3] = 0.5 * e.T, -0.5 * e.T
        for j in range(3):
            a_int[4 * k + 1 + j, a + 3 + j], a_int[4 * k + 1 + j, b + 3 + j] = 0.5, -0.5
    rows = ca.vertcat(w, a_int)
    q_inv_rt = ca.diag(1.0 / _column(q_diag)) @ rows.T
    x = q_inv_rt @ spd_solve(rows @ q_inv_rt, ca.vertcat(wrench_target, internal_target))
    checks = [ca.fabs(x) < ca.inf]  # finite (NaN fails every comparison)
    checks.append(ca.fabs(x) * (1.0 + margin) + margin <= _column(capacity))
    for i in range(n):
        torques = torque_maps[i] @ x[6 * i : 6 * i + 6]
        slack = margin * (1.0 + ca.fabs(torques))
        checks += [torques + slack <= high[i], torques - slack >= low[i]]
    ok = ca.mmin(ca.vertcat(*checks))
    r_hic, r_int = w @ x - wrench_target, a_int @ x - internal_target
    return x, ok, ca.norm_2(r_hic), ca.norm_2(r_int)


def fast_distribution_function(n: int, margin: float) -> ca.Function:
    """fast_distribution_sx of one packed input vector (`input_layout`), Q and the capacities last: the
    function depends on N alone, so one compiled copy serves every distributor of N arms."""
    packed, parts = input_layout(n).sym("packed")
    points, torque_maps, low, high = [], [], [], []
    for k in range(n):
        arm = ARM_STATE.split(parts[f"states[{k}]"])
        points.append(pose_sx(arm["pose"])[:3, 3])
        torque_maps.append(ca.reshape(arm["torque_map"], 6, 6))  # it arrives column by column
        low.append(arm["torque_low"])
        high.append(arm["torque_high"])
    outs = fast_distribution_sx(points, parts["center"], parts["wrench_target"], parts["internal_target"],
                                torque_maps, low, high, parts["q_diag"], parts["capacity"], margin)
    return ca.Function("fast_distribution", [packed], [output_layout(n).vertcat(*outs)])


def cycle_layout(n: int) -> Layout:
    """The packed input's parts the caller fills each cycle, ahead of Q and the capacities."""
    return Layout((("center", 3), ("wrench_target", 6), ("internal_target", 4 * (n - 1)),
                   *((f"states[{k}]", ARM_STATE) for k in range(n))), f"fast distribution input for {n} arms")


def constants_layout(n: int) -> Layout:
    """The packed input's last parts, bound once: the diagonal of Q and the capacity box [N, N m]."""
    return Layout((("q_diag", 6 * n), ("capacity", 6 * n)), f"fast distribution constants for {n} arms")


def input_layout(n: int) -> Layout:
    """The packed input for N arms: the object's centre [m], F_o^d [N; N m], the internal target t (4 per
    pair), each arm's ArmState.vector(), then the diagonal of Q and the capacity box [N, N m] (6N each)."""
    return cycle_layout(n) + constants_layout(n)


def output_layout(n: int) -> Layout:
    """The output for N arms: the grasp wrenches x (6N), ok (1: finite and within every limit), and the
    residuals |W x - F_o^d|, |A_int x - t| [N, N m]."""
    return Layout((("x", 6 * n), ("ok", 1), ("hic_residual", 1), ("internal_residual", 1)),
                  f"fast distribution output for {n} arms")


@lru_cache(maxsize=16)
def _function(n: int, margin: float) -> ca.Function:
    """One compiled fast path per arm count (building the graph for 8 arms takes seconds)."""
    return native(fast_distribution_function(n, margin))


class FastDistribution:
    """The compiled fast path for N arms; call it with the cycle's states and targets."""

    def __init__(self, n: int, q_diag: np.ndarray, capacity: np.ndarray, margin: float):
        self.n = n
        self.function = _function(n, float(margin))
        self._compiled = Compiled(self.function, tail=constants_layout(n).concatenate(q_diag, capacity))
        self._run, self._out = self._compiled.run, self._compiled.outputs[0]
        # the parts are copied into the bound input through a memoryview of it: a slice assignment is a
        # memcpy, cheaper than np.concatenate(out=), whose own cost is the same whatever the parts
        self._input = memoryview(self._compiled.head)
        cycle, out = cycle_layout(n), output_layout(n)
        self._target_slots = tuple(cycle[name] for name in ("center", "wrench_target", "internal_target"))
        self._state_slots = [cycle[f"states[{k}]"] for k in range(n)]
        self._x = out["x"]
        self._scalars = operator.itemgetter(*(out.offset(name) for name in ("ok", "hic_residual", "internal_residual")))

    def __call__(self, states: list[ArmState], center: np.ndarray, wrench_target: np.ndarray,
                 internal_target: np.ndarray) -> tuple[np.ndarray, bool, float, float]:
        """(x (6N, a fresh array), within every limit, |W x - F_o^d| [N, N m], |A_int x - t| [N, N m]).

        float64 vectors take the fast copy; anything numpy can cast is accepted too; ValueError names the
        first input of the wrong size."""
        if len(states) != self.n:
            raise ValueError(f"fast distribution for {self.n} arms: got {len(states)} states")
        put, (at_center, at_wrench, at_internal) = self._input, self._target_slots
        try:
            put[at_center], put[at_wrench], put[at_internal] = center, wrench_target, internal_target
            for slot, state in zip(self._state_slots, states):
                put[slot] = state.vector()
        except (ValueError, TypeError):  # another dtype, a list, or a wrong size: numpy's way, or the error
            parts = [center, wrench_target, internal_target, *[s.vector() for s in states]]
            try:
                np.concatenate([np.ravel(p) for p in parts], out=self._compiled.head)
            except ValueError as err:
                raise ValueError(f"fast distribution for {self.n} arms: {_misfit(self.n, parts)}") from err
        self._run()
        out = self._out
        ok, r_hic, r_int = self._scalars(out.tolist())  # the three in one conversion; x copied out of the buffer
        return out[self._x].copy(), ok >= 1.0, r_hic, r_int


def _misfit(n: int, parts: list) -> str:
    """Which input has the wrong number of numbers (for the error message)."""
    for (name, size), value in zip(cycle_layout(n), parts):
        shape = np.shape(value)
        if shape != (size,):
            return f"{name} must be {size} numbers, got shape {shape}"
    return "the inputs do not fit"
