"""Object movement planner: the reference r_o^d, dr_o^d, ddr_o^d, the feedforward F_o^d and the command F_d.

A path is a sum of minimum-jerk moves: each edge of the rectangle (or each
leg between waypoints) is one move sigma(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5
of its displacement; consecutive moves may overlap by a blend fraction, which
rounds the corners without stopping. A sum of such moves has bounded jerk
(each contributes at most 60 |d| / T^3) and starts and ends at rest.

The profile and its time scaling are CasADi graphs (`path_sx`, `time_scaled_sx`), fused by the
coordination service into its cycle; `PathPlanner.reference` and `time_scaled` evaluate them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from models.arms import GRAVITY
from service.codegen.symbolic import Compiled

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


def time_scaled_sx(velocity, acceleration, rate, rate_dot) -> tuple:
    """(velocity, acceleration) when path time s runs at `rate` [1] of real time, changing at `rate_dot` [1/s]:
    v(s) s' and a(s) s'^2 + v(s) s''."""
    return velocity * rate, acceleration * rate**2 + velocity * rate_dot


@lru_cache(maxsize=1)
def _time_scaling() -> Compiled:
    v, a, rate, rate_dot = ca.SX.sym("v", 6), ca.SX.sym("a", 6), ca.SX.sym("rate"), ca.SX.sym("rate_dot")
    return Compiled(ca.Function("time_scaled", [v, a, rate, rate_dot], list(time_scaled_sx(v, a, rate, rate_dot))))


def time_scaled(ref: Reference, rate: float, rate_dot: float, mass: float) -> Reference:
    """The reference when path time runs at `rate` [1] of real time, changing at `rate_dot` [1/s].

    With path time s(t): velocity v(s) s', acceleration a(s) s'^2 + v(s) s''; the feedforward follows
    the new acceleration. Used to pause and resume a task smoothly.
    """
    velocity, acceleration = _time_scaling()(ref.twist, ref.accel6, np.array([rate]), np.array([rate_dot]))
    wrench = ref.wrench_ff.copy()
    wrench[:3] += mass * (acceleration[:3] - ref.acceleration)
    return Reference(ref.position, velocity[:3], acceleration[:3], ref.rotation, velocity[3:], acceleration[3:],
                     wrench, ref.env_force)


def _min_jerk_sx(tau) -> tuple:
    """sigma, sigma', sigma'' at tau, clamped to [0, 1] (0 before, 1 after)."""
    t = ca.fmin(ca.fmax(tau, 0.0), 1.0)
    return t**3 * (10.0 - 15.0 * t + 6.0 * t**2), 30.0 * t**2 * (1.0 - t) ** 2, 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t)


def path_sx(moves: list[Move], t) -> tuple:
    """(offset from the path's origin [m], velocity [m/s], acceleration [m/s^2]) at path time t [s], as graphs."""
    offset, velocity, acceleration = ca.SX.zeros(3), ca.SX.zeros(3), ca.SX.zeros(3)
    for m in moves:
        s, ds, dds = _min_jerk_sx((t - m.start) / m.duration)
        d = ca.DM(np.asarray(m.displacement, dtype=float))
        offset, velocity, acceleration = (offset + s * d, velocity + ds / m.duration * d,
                                          acceleration + dds / m.duration**2 * d)
    return offset, velocity, acceleration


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
        t = ca.SX.sym("t")
        self._path = Compiled(ca.Function("path", [t], list(path_sx(moves, t))))

    def reference(self, t: float) -> Reference:
        """The reference at time t [s] after the path's start (before: at rest at the origin)."""
        offset, v, a = self._path(np.array([t]))
        wrench = np.array([self.mass * a[0], self.mass * a[1], self.mass * (a[2] + GRAVITY), 0.0, 0.0, 0.0])
        return Reference(self.origin + offset, v, a, self.rotation, np.zeros(3), np.zeros(3), wrench, self.env_force)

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
