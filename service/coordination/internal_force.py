"""The internal-force controller (the paper's section 5): a PI loop on each grasp pair's internal wrench.

The motion loops act on the object's common motion only (see the movement
decomposer), so each pair's squeeze and internal moments are force-controlled:
the command handed to the load distributor is the desired value plus a PI
correction of the measured error, its integral clamped against windup. The
cycle is a CasADi graph (`command_sx`), fused by the coordination service into
its own; `command` evaluates it on numpy arrays.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from service.codegen.symbolic import Compiled


def measured_internal_sx(internal, squeezes):
    """Per pair [squeeze, internal moment x, y, z] from E# F_C and the squeezes, as a graph."""
    return ca.vertcat(*[ca.vertcat(squeezes[k], internal[6 * k + 3 : 6 * k + 6]) for k in range(squeezes.shape[0])])


class InternalForceController:
    """PI on k internal components: command = desired + kp (desired - measured) + ki * integral(error).

    kp [1] and ki [1/s] may change between cycles (they are inputs of the graph, not constants in it).
    """

    def __init__(self, period: float, kp: float, ki: float, size: int, integral_limit: float = 100.0):
        self.period, self.kp, self.ki = period, kp, ki
        self.integral_limit = integral_limit
        self.integral = np.zeros(size)
        sym = ca.SX.sym
        integral, desired, measured, hold, gains = sym("integral", size), sym("desired", size), sym("measured", size), \
            sym("hold_integral"), sym("gains", 2)
        target, new_integral = self.command_sx(integral, desired, measured, hold, gains)
        self._step = Compiled(ca.Function("internal_force", [integral, desired, measured, hold, gains],
                                          [target, new_integral]))

    def reset(self) -> None:
        self.integral = np.zeros_like(self.integral)

    @property
    def gains(self) -> np.ndarray:
        """[kp, ki], the graph's gains input."""
        return np.array([self.kp, self.ki])

    def command_sx(self, integral, desired, measured, hold_integral, gains) -> tuple:
        """(the internal target, the new integral) as a graph; gains = [kp, ki]; hold_integral 0 or 1."""
        kp, ki = gains[0], gains[1]
        error = desired - measured
        limit = self.integral_limit / ca.fmax(ki, 1e-12)
        integrated = ca.fmin(ca.fmax(integral + self.period * error, -limit), limit)
        new_integral = ca.if_else(hold_integral >= 1, integral, integrated)
        return desired + kp * error + ki * new_integral, new_integral

    def command(self, desired: np.ndarray, measured: np.ndarray, hold_integral: bool = False) -> np.ndarray:
        """The internal target for the distributor [N, N m].

        hold_integral: the limits kept the distributor from meeting the last target (a frictional grasp
        that needs more squeeze than desired, say); the integral then stands still instead of winding up.
        """
        target, self.integral = self._step(self.integral, desired, measured, np.array([float(hold_integral)]),
                                           self.gains)
        return target
