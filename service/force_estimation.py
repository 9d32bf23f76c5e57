"""Estimates of the environment's wrench on the object, F_e (the paper's eqs. 5-7, and better ones).

All take the synthesized object state and the measured object wrench W F_C
each cycle (period T) and return F_e [N; N m] in world axes:

- `FiniteDifference("eq5")`: acceleration from two velocities, eq. (5), into eq. (7);
- `FiniteDifference("eq6")`: acceleration from three positions, eq. (6), into eq. (7);
- `FilteredFiniteDifference`: eq. (5) then a second-order low-pass filter on F_e;
- `MomentumObserver`: a generalized-momentum observer that needs no acceleration:
  r = K_O (p - p(0) - integral(W F_C - C_o + r) dt), with p = M_o v; r follows
  F_e through a first-order lag of bandwidth K_O [rad/s].
"""

from __future__ import annotations

import numpy as np

from models.arms import GRAVITY


def object_bias(mass: float, inertia_world: np.ndarray, angular_velocity: np.ndarray) -> np.ndarray:
    """C_o = [-m g; w x (I w)] with g = (0, 0, -9.81) m/s^2 (the paper's eq. 7)."""
    wx, wy, wz = angular_velocity.tolist()
    i = inertia_world.ravel().tolist()
    ix, iy, iz = i[0] * wx + i[1] * wy + i[2] * wz, i[3] * wx + i[4] * wy + i[5] * wz, i[6] * wx + i[7] * wy + i[8] * wz
    return np.array([0.0, 0.0, mass * GRAVITY, wy * iz - wz * iy, wz * ix - wx * iz, wx * iy - wy * ix])


def world_inertia(rotation: np.ndarray, inertia_body: np.ndarray, isotropic: bool) -> np.ndarray:
    """R I_body R^T [kg m^2]; an isotropic inertia (the cubic box's) is the same in every frame."""
    return inertia_body if isotropic else rotation @ inertia_body @ rotation.T


def is_isotropic(inertia_body: np.ndarray) -> bool:
    """A multiple of the identity: R I R^T = I for every rotation."""
    return bool(np.array_equal(inertia_body, inertia_body[0, 0] * np.eye(3)))


def object_inertia_times(mass: float, inertia_world: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M_o v = [m v_linear; I_o v_angular], without forming M_o (this runs every cycle)."""
    out = np.empty(6)
    out[:3] = mass * v[:3]
    out[3:] = inertia_world @ v[3:]
    return out


class FiniteDifference:
    """Eq. (5) or eq. (6) acceleration estimate, then eq. (7)."""

    def __init__(self, period: float, mass: float, inertia_body: np.ndarray, variant: str = "eq5"):
        if variant not in ("eq5", "eq6"):
            raise ValueError(f"variant must be 'eq5' or 'eq6', got {variant!r}")
        self.period, self.mass, self.inertia_body, self.variant = period, mass, inertia_body, variant
        self._isotropic = is_isotropic(np.asarray(inertia_body, dtype=float))
        self.reset()

    def reset(self) -> None:
        self._velocities: list[np.ndarray] = []
        self._poses: list[np.ndarray] = []  # 6-vectors [position; rotation vector relative to the first]

    def acceleration(self, pose6: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """The acceleration estimate [m/s^2; rad/s^2] (zero until enough samples)."""
        dt = self.period
        if self.variant == "eq5":
            self._velocities = (self._velocities + [twist])[-2:]
            if len(self._velocities) < 2:
                return np.zeros(6)
            return (self._velocities[1] - self._velocities[0]) / dt
        self._poses = (self._poses + [pose6])[-3:]
        if len(self._poses) < 3:
            return np.zeros(6)
        return (self._poses[2] - 2.0 * self._poses[1] + self._poses[0]) / dt**2

    def update(self, pose6: np.ndarray, twist: np.ndarray, rotation: np.ndarray, object_wrench: np.ndarray) -> np.ndarray:
        """F_e estimate from eq. (7): M_o a_hat + C_o - W F_C."""
        inertia = world_inertia(rotation, self.inertia_body, self._isotropic)
        acc = self.acceleration(pose6, twist)
        return object_inertia_times(self.mass, inertia, acc) + object_bias(self.mass, inertia, twist[3:]) - object_wrench


class FilteredFiniteDifference(FiniteDifference):
    """Eq. (5) and (7), then a critically damped second-order low-pass filter of bandwidth `cutoff` [rad/s]."""

    def __init__(self, period: float, mass: float, inertia_body: np.ndarray, cutoff: float = 60.0):
        super().__init__(period, mass, inertia_body, "eq5")
        self.cutoff = cutoff

    def reset(self) -> None:
        super().reset()
        self._y = None
        self._dy = np.zeros(6)

    def update(self, pose6, twist, rotation, object_wrench):
        raw = super().update(pose6, twist, rotation, object_wrench)
        if self._y is None:
            self._y = raw.copy()
            return self._y.copy()
        w, dt = self.cutoff, self.period
        # semi-implicit Euler of y'' = w^2 (u - y) - 2 w y'
        self._dy += dt * (w * w * (raw - self._y) - 2.0 * w * self._dy)
        self._y = self._y + dt * self._dy
        return self._y.copy()


class MomentumObserver:
    """Generalized-momentum observer of F_e: no acceleration, a first-order response of bandwidth `gain` [rad/s]."""

    def __init__(self, period: float, mass: float, inertia_body: np.ndarray, gain: float = 50.0):
        self.period, self.mass, self.inertia_body, self.gain = period, mass, inertia_body, gain
        self._isotropic = is_isotropic(np.asarray(inertia_body, dtype=float))
        self._weight = np.array([0.0, 0.0, mass * GRAVITY, 0.0, 0.0, 0.0])
        self.reset()

    def reset(self) -> None:
        self._p0 = None
        self._integral = np.zeros(6)
        self._r = np.zeros(6)

    def update(self, pose6, twist, rotation, object_wrench):
        inertia = world_inertia(rotation, self.inertia_body, self._isotropic)
        p = object_inertia_times(self.mass, inertia, twist)
        if self._p0 is None:
            self._p0 = p
        # d/dt [m v; I w] = W F_C + F_e + [m g; 0]: the gyroscopic term of C_o is part of d(I w)/dt
        self._integral += self.period * (object_wrench - self._weight + self._r)
        self._r = self.gain * (p - self._p0 - self._integral)
        return self._r.copy()


def make_estimator(kind: str, period: float, mass: float, inertia_body: np.ndarray):
    """The estimator named `kind`: eq5, eq6, filtered or observer."""
    if kind in ("eq5", "eq6"):
        return FiniteDifference(period, mass, inertia_body, kind)
    if kind == "filtered":
        return FilteredFiniteDifference(period, mass, inertia_body)
    if kind == "observer":
        return MomentumObserver(period, mass, inertia_body)
    raise ValueError(f"unknown force estimator {kind!r}: expected eq5, eq6, filtered or observer")
