"""The two-arm distribution QP posed in the objectives' coordinates, as one compiled CasADi function.

solvers.distribution poses the QP in r = M x, M = [W; A_int; A_free] (each objective a block of r). For two
arms M^-1 has a closed form: with f_d = (f_1 - f_2) / 2 and m_d = (m_1 - m_2) / 2, r is (F, T, e.f_d, m_d,
a_1.f_d, a_2.f_d), where e is the squeeze axis and a_1, a_2 the shear axes across it (an orthonormal
frame), so f_d = e r_sq + a_1 r_1 + a_2 r_2, f_1,2 = F / 2 +- f_d, and the torques follow from
T = m_1 + m_2 + [p_1 - c]x f_1 + [p_2 - c]x f_2. The graph writes that out, and with it the limits' rows in
r (capacity box, joint-torque headroom, the pads' friction pyramids, rotated from the grasp frame where
they are constant), each scaled to unit length, and the fast path's answer and check (friction included).
One C call a cycle poses what numpy would pose in some sixty calls.

Input: fast_distribution.input_layout(2). Output (`output_layout`): x_eq (12), fits (1), |W x_eq - F_o^d|,
|A_int x_eq - t|, M^-1 (12 x 12 row by row), the limits' rows (m x 12 row by row), their lower and upper
bounds (m each), the target of r (12), then per strict priority its direct try (solvers.distribution
solve_posed): -weights * target, rows and bounds of its second stage with the higher block at its target.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from service.codegen.layout import Layout
from service.codegen.symbolic import Compiled, cross, native, pose_sx, skew
from service.coordination.fast_distribution import constants_layout, cycle_layout, fast_distribution_sx, input_layout
from service.coordination.friction import FRICTION_ROWS, FrictionSpec, pad_pyramid
from service.wire.messages import ARM_STATE, ArmState
from solvers.distribution import ObjectiveCoordinates, second_stage_of
from solvers.priority import Priority

ARMS = 2
"""The closed form of M^-1 is the two-arm one; more arms pose the QP in numpy (solvers.distribution)."""
INTERNAL = 4
"""Controlled internal components of two arms: the squeeze and three moments."""


def limit_count(friction_rows: int) -> int:
    """Rows of the limits for two arms: per arm 6 capacity, 6 torque and its friction rows."""
    return ARMS * (12 + friction_rows)


DIRECT = {p: second_stage_of(12, INTERNAL, p) for p in (Priority.HIC_FIRST, Priority.INTERNAL_FIRST)}
"""Per strict priority: its higher block of r, the columns its direct try solves for, and their weights."""


def output_layout(friction_rows: int) -> Layout:
    m = limit_count(friction_rows)
    direct = []
    for priority, (_, rest, _) in DIRECT.items():
        direct += [(f"{priority}_f", _size(rest)), (f"{priority}_rows", m * _size(rest)), (f"{priority}_lower", m),
                   (f"{priority}_upper", m)]
    return Layout((("x", 12), ("fits", 1), ("hic_residual", 1), ("internal_residual", 1), ("to_wrenches", 144),
                   ("limit_rows", 12 * m), ("lower", m), ("upper", m), ("target", 12), *direct),
                  f"distribution posing output, {m} limit rows")


def _size(columns: slice | np.ndarray) -> int:
    return len(np.arange(12)[columns])


def _unit(v):
    return v / ca.norm_2(v)


def qp_posing_function(friction: FrictionSpec | None, margin: float) -> ca.Function:
    """The posing graph for two arms, with the pads' friction pyramids if `friction`."""
    packed, parts = input_layout(ARMS).sym("packed")
    arms = [ARM_STATE.split(parts[f"states[{k}]"]) for k in range(ARMS)]
    poses = [pose_sx(a["pose"]) for a in arms]
    points = [p[:3, 3] for p in poses]
    torque_maps = [ca.reshape(a["torque_map"], 6, 6) for a in arms]  # J^T, column by column on the wire
    low, high = [a["torque_low"] for a in arms], [a["torque_high"] for a in arms]
    center, wrench, internal = parts["center"], parts["wrench_target"], parts["internal_target"]
    capacity = parts["capacity"]
    x_eq, ok, r_hic, r_int = fast_distribution_sx(points, center, wrench, internal, torque_maps, low, high,
                                                  parts["q_diag"], capacity, margin)

    e = _unit(points[1] - points[0])
    helper = ca.if_else(ca.fabs(e[2]) < 0.9, ca.DM([0.0, 0.0, 1.0]), ca.DM([0.0, 1.0, 0.0]))
    a1 = _unit(cross(e, helper))
    a2 = cross(e, a1)
    r = ca.SX.sym("r", 12)
    f_d = e * r[6] + a1 * r[10] + a2 * r[11]
    f_1, f_2 = r[0:3] / 2 + f_d, r[0:3] / 2 - f_d
    m_sum = r[3:6] - skew(points[0] - center) @ f_1 - skew(points[1] - center) @ f_2
    m_1, m_2 = m_sum / 2 + r[7:10], m_sum / 2 - r[7:10]
    to_wrenches = ca.jacobian(ca.vertcat(f_1, m_1, f_2, m_2), r)  # M^-1: r appears linearly

    f_eq_d = (x_eq[0:3] - x_eq[6:9]) / 2
    target = ca.vertcat(wrench, internal, ca.dot(a1, f_eq_d), ca.dot(a2, f_eq_d))

    rows, lower, upper, fits = [], [], [], [ok]
    for i in range(ARMS):
        block = to_wrenches[6 * i : 6 * i + 6, :]
        rows += [block, torque_maps[i] @ block]
        lower += [-capacity[6 * i : 6 * i + 6], low[i]]
        upper += [capacity[6 * i : 6 * i + 6], high[i]]
        if friction is not None:
            local, f_lo, f_hi = (ca.DM(a) for a in pad_pyramid(friction))
            rot_t = poses[i][:3, :3].T
            world = local @ ca.diagcat(rot_t, rot_t)  # the grasp frame's rows on world wrenches
            rows.append(world @ block)
            lower.append(f_lo)
            upper.append(f_hi)
            values = world @ x_eq[6 * i : 6 * i + 6]
            slack = margin * (1.0 + ca.fabs(values))
            fits += [values + slack <= f_hi, values - slack >= f_lo]
    rows, lower, upper = ca.vertcat(*rows), ca.vertcat(*lower), ca.vertcat(*upper)
    scale = 1.0 / ca.sqrt(ca.sum2(rows * rows))  # every row has a nonzero entry: M^-1 is invertible
    rows = rows * ca.repmat(scale, 1, 12)
    lower, upper = lower * scale, upper * scale
    direct = []
    for first, rest, weights in DIRECT.values():  # stage 2 with the higher block at its target
        held = rows[:, first] @ target[first]
        rest = np.arange(12)[rest].tolist()
        columns = ca.horzcat(*[rows[:, j] for j in rest])
        direct += [-ca.DM(weights) * target[rest], ca.reshape(columns.T, columns.numel(), 1), lower - held,
                   upper - held]
    out = output_layout(_friction_rows(friction)).vertcat(
        x_eq, ca.mmin(ca.vertcat(*fits)), r_hic, r_int, ca.reshape(to_wrenches.T, 144, 1),
        ca.reshape(rows.T, rows.numel(), 1), lower, upper, target, *direct)
    return ca.Function("qp_posing", [packed], [ca.densify(out)])


def _friction_rows(friction: FrictionSpec | None) -> int:
    return 0 if friction is None else FRICTION_ROWS


@lru_cache(maxsize=8)
def _function(friction: FrictionSpec | None, margin: float) -> ca.Function:
    return native(qp_posing_function(friction, margin))


class QPPosing:
    """The compiled two-arm posing; call it with the cycle's states and targets."""

    def __init__(self, q_diag: np.ndarray, capacity: np.ndarray, margin: float, friction: FrictionSpec | None):
        self.function = _function(friction, float(margin))
        self._compiled = Compiled(self.function, tail=constants_layout(ARMS).concatenate(q_diag, capacity))
        self._input = memoryview(self._compiled.head)
        cycle = cycle_layout(ARMS)
        self._slots = [cycle[name] for name in ("center", "wrench_target", "internal_target")]
        self._state_slots = [cycle[f"states[{k}]"] for k in range(ARMS)]
        layout = output_layout(_friction_rows(friction))
        self.limit_rows = limit_count(_friction_rows(friction))
        self._out = self._compiled.outputs[0]
        self._slices = [layout[name] for name in ("x", "to_wrenches", "limit_rows", "lower", "upper", "target")]
        self._direct = {priority: [layout[f"{priority}_{part}"] for part in ("f", "rows", "lower", "upper")]
                        for priority in DIRECT}
        self._direct_columns = {priority: _size(rest) for priority, (_, rest, _) in DIRECT.items()}
        self._scalars = [layout.offset(name) for name in ("fits", "hic_residual", "internal_residual")]

    def __call__(self, states: list[ArmState], center: np.ndarray, wrench_target: np.ndarray,
                 internal_target: np.ndarray) -> tuple[np.ndarray, bool, float, float, ObjectiveCoordinates]:
        """(x_eq (12), it fits every limit, its two residuals [N, N m], the QP in r (fresh arrays))."""
        put = self._input
        try:
            for slot, value in zip(self._slots, (center, wrench_target, internal_target)):
                put[slot] = value
            for slot, state in zip(self._state_slots, states):
                put[slot] = state.vector()
        except (ValueError, TypeError):  # not float64 vectors of the right size: numpy's way, or numpy's error
            for slot, value in zip(self._slots, (center, wrench_target, internal_target)):
                self._compiled.head[slot] = np.asarray(value, dtype=float).ravel()
            for slot, state in zip(self._state_slots, states):
                self._compiled.head[slot] = state.vector()
        self._compiled.run()
        out = self._out.copy()  # one copy, the parts its views: the buffer is the next call's
        x, to_wrenches, rows, lower, upper, target = (out[part] for part in self._slices)
        fits, r_hic, r_int = (out[i] for i in self._scalars)
        m, direct = self.limit_rows, {}
        for priority, (f, d_rows, d_lower, d_upper) in self._direct.items():
            direct[priority] = (out[f], out[d_rows].reshape(m, self._direct_columns[priority]), out[d_lower],
                                out[d_upper])
        oc = ObjectiveCoordinates(to_wrenches.reshape(12, 12), rows.reshape(m, 12), lower, upper, target, INTERNAL,
                                  direct)
        return x, bool(fits >= 1.0), float(r_hic), float(r_int), oc
