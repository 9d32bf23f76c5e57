"""The internal-force controller (the paper's section 5): a PI loop on each grasp pair's internal wrench.

The motion loops act on the object's common motion only (see the movement
decomposer), so each pair's squeeze and internal moments are force-controlled:
the command handed to the load distributor is the desired value plus a PI
correction of the measured error, its integral clamped against windup.
"""

from __future__ import annotations

import numpy as np


class InternalForceController:
    """PI on k internal components: command = desired + kp (desired - measured) + ki * integral(error)."""

    def __init__(self, period: float, kp: float, ki: float, size: int, integral_limit: float = 100.0):
        self.period, self.kp, self.ki = period, kp, ki
        self.integral_limit = integral_limit
        self.integral = np.zeros(size)

    def reset(self) -> None:
        self.integral[:] = 0.0

    def command(self, desired: np.ndarray, measured: np.ndarray, hold_integral: bool = False) -> np.ndarray:
        """The internal target for the distributor [N, N m].

        hold_integral: the limits kept the distributor from meeting the last target (a frictional grasp
        that needs more squeeze than desired, say); the integral then stands still instead of winding up.
        """
        error = desired - measured
        if hold_integral:
            return desired + self.kp * error + self.ki * self.integral
        self.integral = np.clip(self.integral + self.period * error, -self.integral_limit / max(self.ki, 1e-12),
                                self.integral_limit / max(self.ki, 1e-12))
        return desired + self.kp * error + self.ki * self.integral


def measured_internal(internal: np.ndarray, squeezes: np.ndarray) -> np.ndarray:
    """Per pair [squeeze, internal moment x, y, z] from E# F_C and the squeezes."""
    out = []
    for k, s in enumerate(squeezes):
        out += [s, *internal[6 * k + 3 : 6 * k + 6]]
    return np.array(out)
