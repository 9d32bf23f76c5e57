"""The physical bounds of every number on the wire, per kind and arm: a message outside them is refused.

A finite number can still be one no arm, sensor or task makes (1e300 passes a finiteness test). Each body's
floats get a lower and an upper bound from the cell: joint angles within the arm's limits and a margin,
torques within its torque limits, poses within its reach, forces within the sensors' full scale, speeds
within what the arms can move; a pose's quaternion must be a unit one. Bounds are generous: a clean run never
comes near them, and a message outside is not a measurement or a command of this cell.
"""

from __future__ import annotations

import numpy as np

from models.cell import Cell
from service.wire.protocol import LAYOUTS, Kind

RANGE = "range"
"""Refusal: a number outside its physical bounds, or a quaternion that is not a unit one."""

JOINT_MARGIN = 0.2
"""[rad] a joint reading may lie this far past the arm's joint limits (the simulated joints are not stopped
hard at them)."""
JOINT_SPEED = 20.0
"""[rad/s] above any joint speed of these arms."""
LINEAR_SPEED, ANGULAR_SPEED = 10.0, 40.0
"""[m/s], [rad/s] above any speed of a grasp frame or the box."""
LINEAR_ACCELERATION, ANGULAR_ACCELERATION = 200.0, 2000.0
"""[m/s^2], [rad/s^2] above any acceleration a setpoint asks for."""
FORCE_RANGE, MOMENT_RANGE = 1000.0, 100.0
"""[N], [N m] per axis: the full scale of a wrist sensor, and of any wrench a claw can exert on the box."""
REACH_MARGIN = 0.2
"""[m] a grasp frame lies within the arm's reach (its links and claw stretched) plus this, per world axis."""
TORQUE_TOLERANCE = 1e-9
"""Relative: commanded torques are clipped to the limits exactly; this much more is rounding."""
MAX_TIME = 1e7
"""[s] the latest simulated time a message may carry (some four months of running)."""
QUATERNION_TOLERANCE = 1e-6
"""| |q|^2 - 1 | of a pose's unit quaternion."""


class BodyBounds:
    """Bounds on one kind's body for one arm: low <= body <= high float by float, and unit quaternions where
    `quaternions` say (the first float of each). One caller at a time: the check works in buffers of its own."""

    __slots__ = ("low", "high", "quaternions", "center", "half", "_distance", "_inside")

    def __init__(self, low: np.ndarray, high: np.ndarray, quaternions: tuple[int, ...] = ()):
        low, high = np.array(low, dtype=float), np.array(high, dtype=float)
        if low.shape != high.shape or low.ndim != 1 or (low > high).any():
            raise ValueError("bounds: low and high must be vectors of one length, low <= high")
        self.low, self.high, self.quaternions = low, high, tuple(quaternions)
        self.center, self.half = (low + high) / 2.0, (high - low) / 2.0
        """The check's own form: |body - center| <= half (the C path's too, so both round alike)."""
        self._distance, self._inside = np.empty_like(low), np.empty(low.shape, dtype=bool)

    def admits(self, body: np.ndarray) -> bool:
        """Whether every float of the body (finite: the decoder checked) lies within its bounds."""
        distance = np.subtract(body, self.center, out=self._distance)
        np.abs(distance, out=distance)
        if 0 in np.less_equal(distance, self.half, out=self._inside).tobytes():
            return False
        for at in self.quaternions:
            w, x, y, z = body[at : at + 4].tolist()
            if abs(w * w + x * x + y * y + z * z - 1.0) > QUATERNION_TOLERANCE:
                return False
        return True


def _six(linear: float, angular: float) -> np.ndarray:
    return np.array([linear] * 3 + [angular] * 3)


class WireBounds:
    """BodyBounds per (kind, arm index) for one cell's arms (`for_cell`), and the check a receiver makes."""

    def __init__(self, bounds: dict[tuple[Kind, int], BodyBounds], max_time: float = MAX_TIME):
        self._bounds = dict(bounds)
        self.max_time = max_time
        """[s] the latest simulated time a message's header may carry (the earliest: 0)."""

    @classmethod
    def for_cell(cls, cell: Cell) -> WireBounds:
        bounds = {}
        for k, spec in enumerate(cell.specs):
            frame0 = cell.world_T_frame0(k)[:3, 3]
            reach = sum(abs(row.a) + abs(row.d) for row in spec.dh) + spec.claw.length + REACH_MARGIN
            torque = spec.torque_limits * (1.0 + TORQUE_TOLERANCE)
            position = (frame0 - reach, frame0 + reach)
            unit = np.ones(4) * (1.0 + QUATERNION_TOLERANCE)
            pose = (np.concatenate([position[0], -unit]), np.concatenate([position[1], unit]))
            twist, wrench = _six(LINEAR_SPEED, ANGULAR_SPEED), _six(FORCE_RANGE, MOMENT_RANGE)
            lever = max(1.0, reach)  # J^T: metres per radian on its force rows, one on its moment rows
            parts = {
                Kind.SENSOR_FRAME: {
                    "q": (spec.lower - JOINT_MARGIN, spec.upper + JOINT_MARGIN),
                    "dq": (-np.full(spec.dof, JOINT_SPEED), np.full(spec.dof, JOINT_SPEED)),
                    "wrench_sensor": (-wrench, wrench), "contact_force": (-FORCE_RANGE, FORCE_RANGE)},
                Kind.TORQUE_COMMAND: {"torques": (-torque, torque)},
                Kind.ARM_STATE: {
                    "pose": pose, "twist": (-twist, twist), "wrench": (-wrench, wrench),
                    "torque_map": (-np.full(36, lever), np.full(36, lever)),
                    # the limits less the motion torques
                    "torque_low": (-2.0 * torque, torque), "torque_high": (-torque, 2.0 * torque)},
                Kind.ARM_SETPOINT: {
                    "pose": pose, "twist": (-twist, twist),
                    "acceleration": (-_six(LINEAR_ACCELERATION, ANGULAR_ACCELERATION),
                                     _six(LINEAR_ACCELERATION, ANGULAR_ACCELERATION)),
                    "wrench": (-wrench, wrench)},
            }
            for kind, fields in parts.items():
                layout = LAYOUTS[kind]
                low, high = np.empty(layout.size), np.empty(layout.size)
                for name, (lo, hi) in fields.items():
                    low[layout.slice(name)], high[layout.slice(name)] = lo, hi
                if set(fields) != set(layout.names):
                    raise AssertionError(f"{kind.name}: bounds for {sorted(fields)}, fields {layout.names}")
                quaternions = (layout.offset("pose") + 3,) if "pose" in fields else ()
                bounds[kind, k] = BodyBounds(low, high, quaternions)
        return cls(bounds)

    def of(self, kind: Kind, arm: int) -> BodyBounds:
        """The bounds of `kind`'s body for arm index `arm` (KeyError for a kind or arm this cell has not)."""
        return self._bounds[kind, arm]

    def admits(self, kind: Kind, arm: int, body: np.ndarray) -> bool:
        """Whether `body` (finite: decoded) lies within the bounds of `kind` for arm `arm`; False for an arm
        index the cell does not have."""
        bounds = self._bounds.get((kind, arm))
        return bounds is not None and bounds.admits(body)
