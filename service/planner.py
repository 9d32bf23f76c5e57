"""Object movement planner: the reference r_o^d, dr_o^d, ddr_o^d, the feedforward F_o^d and the command F_d.

A path is a sum of minimum-jerk moves: each edge of the rectangle (or each
leg between waypoints) is one move sigma(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5
of its displacement; consecutive moves may overlap by a blend fraction, which
rounds the corners without stopping. A sum of such moves has bounded jerk
(each contributes at most 60 |d| / T^3) and starts and ends at rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.arms import GRAVITY

PEAK_SPEED_FACTOR = 1.875
"""Peak of d(sigma)/d(tau): a move of length L over T seconds peaks at 1.875 L / T."""


@dataclass(frozen=True)
class Move:
    """One minimum-jerk move of `displacement` [m] starting at `start` [s] lasting `duration` [s]."""

    start: float
    duration: float
    displacement: np.ndarray


@dataclass(frozen=True)
class Reference:
    """The object's reference at one instant (world frame).

    position [m], velocity [m/s], acceleration [m/s^2]; rotation (3x3),
    angular velocity [rad/s], angular acceleration [rad/s^2]; wrench_ff: the
    feedforward object wrench F_o^d = M_o a + C_o [N; N m] for the reference
    motion; env_force: the commanded environment force F_d [N; N m].
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    rotation: np.ndarray
    angular_velocity: np.ndarray
    angular_acceleration: np.ndarray
    wrench_ff: np.ndarray
    env_force: np.ndarray

    @property
    def twist(self) -> np.ndarray:
        return np.concatenate([self.velocity, self.angular_velocity])

    @property
    def accel6(self) -> np.ndarray:
        return np.concatenate([self.acceleration, self.angular_acceleration])


def time_scaled(ref: Reference, rate: float, rate_dot: float, mass: float) -> Reference:
    """The reference when path time runs at `rate` [1] of real time, changing at `rate_dot` [1/s].

    With path time s(t): velocity v(s) s', acceleration a(s) s'^2 + v(s) s''; the feedforward follows
    the new acceleration. Used to pause and resume a task smoothly.
    """
    if rate == 1.0 and rate_dot == 0.0:
        return ref
    velocity = ref.velocity * rate
    acceleration = ref.acceleration * rate**2 + ref.velocity * rate_dot
    wrench = ref.wrench_ff.copy()
    wrench[:3] += mass * (acceleration - ref.acceleration)
    return Reference(ref.position, velocity, acceleration, ref.rotation, ref.angular_velocity * rate,
                     ref.angular_acceleration * rate**2 + ref.angular_velocity * rate_dot, wrench, ref.env_force)


def _min_jerk(tau: np.ndarray | float) -> tuple[float, float, float]:
    """sigma, sigma', sigma'' at tau in [0, 1] (0 before, 1 after)."""
    t = min(max(float(tau), 0.0), 1.0)
    s = t**3 * (10.0 - 15.0 * t + 6.0 * t**2)
    ds = 30.0 * t**2 * (1.0 - t) ** 2
    dds = 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t)
    return s, ds, dds


class PathPlanner:
    """Reference along a sum of minimum-jerk moves starting at `start_time` [s] from `origin` [m]."""

    def __init__(self, origin: np.ndarray, moves: list[Move], rotation: np.ndarray, mass: float,
                 env_force: np.ndarray | None = None):
        self.origin = np.asarray(origin, dtype=float)
        self.moves = moves
        self.rotation = np.asarray(rotation, dtype=float)
        self.mass = mass
        self.env_force = np.zeros(6) if env_force is None else np.asarray(env_force, dtype=float)
        self.duration = max((m.start + m.duration for m in moves), default=0.0)
        self._zero3 = np.zeros(3)
        self._displacements = [tuple(float(x) for x in m.displacement) for m in moves]

    def reference(self, t: float) -> Reference:
        """The reference at time t [s] after the path's start (before: at rest at the origin)."""
        p = self.origin.tolist()
        v = [0.0, 0.0, 0.0]
        a = [0.0, 0.0, 0.0]
        for m, d in zip(self.moves, self._displacements):  # on Python floats: a handful of moves a cycle
            if t <= m.start:
                continue
            s, ds, dds = _min_jerk((t - m.start) / m.duration)
            ds, dds = ds / m.duration, dds / m.duration**2
            for i in range(3):
                p[i] += s * d[i]
                v[i] += ds * d[i]
                a[i] += dds * d[i]
        wrench = np.array([self.mass * a[0], self.mass * a[1], self.mass * (a[2] + GRAVITY), 0.0, 0.0, 0.0])
        return Reference(np.array(p), np.array(v), np.array(a), self.rotation, self._zero3, self._zero3, wrench,
                         self.env_force)

    def max_speed(self, samples: int = 4000) -> float:
        """Largest reference speed [m/s] over the path, sampled."""
        times = np.linspace(0.0, self.duration, samples)
        return float(max(np.linalg.norm(self.reference(t).velocity) for t in times))


def rectangle_moves(width: float, height: float, peak_speed: float, blend: float, laps: int,
                    plane_axes: tuple[int, int] = (1, 2)) -> list[Move]:
    """Moves from the centre to the lower-left corner, `laps` times around, and back to the centre.

    width [m] along the first plane axis (world Y), height [m] along the second
    (world Z); each edge peaks at `peak_speed` [m/s] when taken alone; `blend`
    in [0, 1) is the fraction of an edge's duration overlapped with the next.
    """
    ay, az = plane_axes

    def vec(dy: float, dz: float) -> np.ndarray:
        d = np.zeros(3)
        d[ay], d[az] = dy, dz
        return d

    legs = [vec(-width / 2, -height / 2)]
    for _ in range(laps):
        legs += [vec(width, 0.0), vec(0.0, height), vec(-width, 0.0), vec(0.0, -height)]
    legs.append(vec(width / 2, height / 2))
    moves, start = [], 0.0
    for i, d in enumerate(legs):
        duration = PEAK_SPEED_FACTOR * np.linalg.norm(d) / peak_speed
        moves.append(Move(start, duration, d))
        corner = 0 < i < len(legs) - 2  # blend only between rectangle edges, not the approach and return
        start += duration * (1.0 - blend) if corner else duration
    return moves


def waypoint_moves(waypoints: list[tuple[float, float, float]], plane_axes: tuple[int, int] = (1, 2)) -> list[Move]:
    """Moves through timed waypoints (t [s], y [m], z [m]), offsets from the start; stops at each waypoint."""
    ay, az = plane_axes
    moves, prev_t, prev = [], 0.0, np.zeros(3)
    for t, y, z in waypoints:
        target = np.zeros(3)
        target[ay], target[az] = y, z
        moves.append(Move(prev_t, t - prev_t, target - prev))
        prev_t, prev = t, target
    return moves
