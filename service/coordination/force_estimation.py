"""Estimates of the environment's wrench on the object, F_e (the paper's eqs. 5-7, and better ones).

All take the synthesized object state and the measured object wrench W F_C
each cycle, dt after the last (the period T, or more when a real-time service
skipped ticks), and return F_e [N; N m] in world axes:

- `FiniteDifference("eq5")`: acceleration from two velocities, eq. (5), into eq. (7);
- `FiniteDifference("eq6")`: acceleration from three positions, eq. (6), into eq. (7);
- `FilteredFiniteDifference`: eq. (5) then a second-order low-pass filter on F_e;
- `MomentumObserver`: a generalized-momentum observer that needs no acceleration:
  r = K_O (p - p(0) - integral(W F_C - C_o + r) dt), with p = M_o v; r follows
  F_e through a first-order lag of bandwidth K_O [rad/s].

Each estimator's cycle is a CasADi graph of its state (`step_sx`), fused by the coordination service
into its own cycle; `update` evaluates it on numpy arrays.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from models.arms import GRAVITY
from service.codegen.layout import Layout
from service.codegen.symbolic import Compiled, cross, rotation_sx

EQ5_STATE = Layout((("twist", 6), ("seen", 1)), "eq5 state")
"""Eq. (5)'s state: the previous twist [m/s; rad/s], samples seen (0 or 1)."""
EQ6_STATE = Layout((("pose6", 6), ("pose6_before", 6), ("seen", 1), ("before_dt", 1)), "eq6 state")
"""Eq. (6)'s state: the previous pose6 [m, rad], the one before, samples seen (0 to 2), the time between those
two [s]."""
FILTER_STATE = Layout((("y", 6), ("dy", 6), ("started", 1)), "filter state")
"""The low-pass filter's state: its output y [N; N m], its rate, started (0 or 1)."""
OBSERVER_STATE = Layout((("p0", 6), ("started", 1), ("integral", 6), ("r", 6)), "observer state")
"""The momentum observer's state: the first momentum p(0), started (0 or 1), the integral, the last estimate r."""


def object_bias(mass: float, inertia_world: np.ndarray, angular_velocity: np.ndarray) -> np.ndarray:
    """C_o = [-m g; w x (I w)] with g = (0, 0, -9.81) m/s^2 (the paper's eq. 7), on numpy arrays."""
    return np.concatenate([[0.0, 0.0, mass * GRAVITY], np.cross(angular_velocity, inertia_world @ angular_velocity)])


def object_bias_sx(mass: float, inertia_world, angular_velocity):
    """C_o as a graph."""
    return ca.vertcat(0.0, 0.0, mass * GRAVITY, cross(angular_velocity, inertia_world @ angular_velocity))


def world_inertia_sx(rotation, inertia_body: np.ndarray):
    """R I_body R^T [kg m^2] as a graph; an isotropic inertia (the cubic box's) is the same in every frame."""
    if is_isotropic(inertia_body):
        return ca.DM(inertia_body)
    return rotation @ ca.DM(inertia_body) @ rotation.T


def momentum_sx(mass: float, inertia_world, v):
    """M_o v = [m v_linear; I_o v_angular] as a graph, without forming M_o."""
    return ca.vertcat(mass * v[:3], inertia_world @ v[3:])


def is_isotropic(inertia_body: np.ndarray) -> bool:
    """A multiple of the identity: R I R^T = I for every rotation."""
    inertia_body = np.asarray(inertia_body, dtype=float)
    return bool(np.array_equal(inertia_body, inertia_body[0, 0] * np.eye(3)))


REPLAY_CHUNK = 1024
"""Samples per evaluation when an estimator replays a recorded series."""


class GraphEstimator:
    """An estimator whose cycle is a graph of its state: F_e, state' = step_sx(state, pose6, twist, R, W F_C)."""

    state_size = 0

    def __init__(self, period: float, mass: float, inertia_body: np.ndarray):
        self.period, self.mass = period, mass
        self.inertia_body = np.asarray(inertia_body, dtype=float)
        sym = ca.SX.sym
        state, pose6, twist, rotation, wrench, dt = (sym("state", self.state_size), sym("pose6", 6), sym("twist", 6),
                                                     sym("rotation", 9), sym("object_wrench", 6), sym("dt"))
        f_e, new_state = self.step_sx(state, pose6, twist, rotation_sx(rotation), wrench, dt)
        self._step = Compiled(ca.Function(type(self).__name__, [state, pose6, twist, rotation, wrench, dt],
                                          [f_e, new_state]))
        # the same cycle with the state first, for replaying a recorded series in one evaluation (mapaccum)
        self._accumulate = ca.Function(f"{type(self).__name__}_accumulate", [state, pose6, twist, rotation, wrench, dt],
                                       [new_state, f_e])
        self._replays: dict[int, ca.Function] = {}
        self.reset()

    def reset(self) -> None:
        self.state = np.zeros(self.state_size)

    def step_sx(self, state, pose6, twist, rotation, object_wrench, dt) -> tuple:
        """(F_e, state') as a graph; dt [s]: the time since the last sample (the period, or more when the
        service skipped ticks)."""
        raise NotImplementedError

    def update(self, pose6: np.ndarray, twist: np.ndarray, rotation: np.ndarray, object_wrench: np.ndarray,
               dt: float | None = None) -> np.ndarray:
        """The F_e estimate [N; N m] of this cycle, dt [s] after the last (None: one period)."""
        f_e, self.state = self._step(self.state, pose6, twist, rotation, object_wrench,
                                     self.period if dt is None else dt)
        return f_e

    def replay(self, pose6: np.ndarray, twist: np.ndarray, rotation: np.ndarray,
               object_wrench: np.ndarray, dt: np.ndarray | None = None) -> np.ndarray:
        """`update` over a recorded series, a chunk per evaluation: pose6, twist, object_wrench (n x 6), rotation
        (n x 3 x 3), dt (n) [s] each sample's time since the one before (None: one period each); the n
        estimates (n x 6). The state carries on from the current one to after the last sample."""
        n = len(pose6)
        dt = np.full(n, self.period) if dt is None else np.asarray(dt, dtype=float).reshape(n)
        columns = [np.asarray(pose6, dtype=float).reshape(n, 6).T, np.asarray(twist, dtype=float).reshape(n, 6).T,
                   np.asarray(rotation, dtype=float).reshape(n, 9).T,
                   np.asarray(object_wrench, dtype=float).reshape(n, 6).T, dt.reshape(1, n)]
        estimates = []
        # in chunks: CasADi builds a mapaccum in time that grows faster than its length, so one over a whole
        # recording would take long to build
        for start in range(0, n, REPLAY_CHUNK):
            stop = min(start + REPLAY_CHUNK, n)
            if stop - start not in self._replays:
                self._replays[stop - start] = self._accumulate.mapaccum(stop - start)
            states, chunk = self._replays[stop - start](self.state, *(c[:, start:stop] for c in columns))
            self.state = np.array(states[:, -1]).ravel()
            estimates.append(np.array(chunk).T)
        return np.concatenate(estimates) if estimates else np.zeros((0, 6))


class FiniteDifference(GraphEstimator):
    """Eq. (5) or eq. (6) acceleration estimate, then eq. (7).

    State: eq5 [previous twist (6), samples seen (0 or 1)]; eq6 [previous pose6 (6), the one before (6),
    samples seen (0 to 2), the time between those two [s]]: the second difference taken on uneven samples too
    (a service that skipped ticks). The acceleration is zero until enough samples.
    """

    filter_state: Layout | None = None  # the state a subclass keeps after the differences'

    def __init__(self, period: float, mass: float, inertia_body: np.ndarray, variant: str = "eq5"):
        if variant not in ("eq5", "eq6"):
            raise ValueError(f"variant must be 'eq5' or 'eq6', got {variant!r}")
        self.variant = variant
        self.differences = EQ5_STATE if variant == "eq5" else EQ6_STATE
        self.state_layout = (self.differences if self.filter_state is None
                             else Layout((("differences", self.differences),)) + self.filter_state)
        self.state_size = self.state_layout.size
        super().__init__(period, mass, inertia_body)

    def acceleration_sx(self, state, pose6, twist, dt) -> tuple:
        s = self.differences.split(state)
        if self.variant == "eq5":
            acc = ca.if_else(s["seen"] >= 1, (twist - s["twist"]) / dt, ca.SX.zeros(6))
            return acc, EQ5_STATE.vertcat(twist=twist, seen=1.0)
        before = s["before_dt"]
        second = 2.0 * ((pose6 - s["pose6"]) / dt - (s["pose6"] - s["pose6_before"]) / before) / (dt + before)
        acc = ca.if_else(s["seen"] >= 2, second, ca.SX.zeros(6))
        return acc, EQ6_STATE.vertcat(pose6=pose6, pose6_before=s["pose6"], seen=ca.fmin(s["seen"] + 1.0, 2.0),
                                      before_dt=dt)

    def step_sx(self, state, pose6, twist, rotation, object_wrench, dt):
        inertia = world_inertia_sx(rotation, self.inertia_body)
        acc, new_state = self.acceleration_sx(state, pose6, twist, dt)
        f_e = (momentum_sx(self.mass, inertia, acc) + object_bias_sx(self.mass, inertia, twist[3:])
               - object_wrench)  # (7)
        return f_e, new_state


class FilteredFiniteDifference(FiniteDifference):
    """Eq. (5) and (7), then a critically damped second-order low-pass filter of bandwidth `cutoff` [rad/s].

    State: eq5's (7), the filter's output y (6) and its rate (6), started (0 or 1): the first raw
    estimate starts the filter.
    """

    filter_state = FILTER_STATE

    def __init__(self, period: float, mass: float, inertia_body: np.ndarray, cutoff: float = 60.0):
        self.cutoff = cutoff
        FiniteDifference.__init__(self, period, mass, inertia_body, "eq5")

    def step_sx(self, state, pose6, twist, rotation, object_wrench, dt):
        s = self.state_layout.split(state)
        raw, fd_state = FiniteDifference.step_sx(self, s["differences"], pose6, twist, rotation, object_wrench, dt)
        y, dy, started = s["y"], s["dy"], s["started"]
        w = self.cutoff
        # semi-implicit Euler of y'' = w^2 (u - y) - 2 w y'
        dy_next = dy + dt * (w * w * (raw - y) - 2.0 * w * dy)
        y_next = y + dt * dy_next
        out = ca.if_else(started >= 1, y_next, raw)
        return out, self.state_layout.vertcat(differences=fd_state, y=out, dy=ca.if_else(started >= 1, dy_next, dy),
                                              started=1.0)


class MomentumObserver(GraphEstimator):
    """Generalized-momentum observer of F_e: no acceleration, a first-order response of bandwidth `gain` [rad/s].

    State: the first momentum p(0) (6), started (0 or 1), the integral (6), the last estimate r (6).
    """

    state_layout = OBSERVER_STATE
    state_size = OBSERVER_STATE.size

    def __init__(self, period: float, mass: float, inertia_body: np.ndarray, gain: float = 50.0):
        self.gain = gain
        super().__init__(period, mass, inertia_body)

    def step_sx(self, state, pose6, twist, rotation, object_wrench, dt):
        p = momentum_sx(self.mass, world_inertia_sx(rotation, self.inertia_body), twist)
        s = OBSERVER_STATE.split(state)
        p0 = ca.if_else(s["started"] >= 1, s["p0"], p)
        weight = ca.DM([0.0, 0.0, self.mass * GRAVITY, 0.0, 0.0, 0.0])
        # d/dt [m v; I w] = W F_C + F_e + [m g; 0]: the gyroscopic term of C_o is part of d(I w)/dt
        integral = s["integral"] + dt * (object_wrench - weight + s["r"])
        r = self.gain * (p - p0 - integral)
        return r, OBSERVER_STATE.vertcat(p0=p0, started=1.0, integral=integral, r=r)


def make_estimator(kind: str, period: float, mass: float, inertia_body: np.ndarray):
    """The estimator named `kind`: eq5, eq6, filtered or observer."""
    if kind in ("eq5", "eq6"):
        return FiniteDifference(period, mass, inertia_body, kind)
    if kind == "filtered":
        return FilteredFiniteDifference(period, mass, inertia_body)
    if kind == "observer":
        return MomentumObserver(period, mass, inertia_body)
    raise ValueError(f"unknown force estimator {kind!r}: expected eq5, eq6, filtered or observer")
