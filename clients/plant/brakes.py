"""The drives' standstill hold: an arm whose controller is gone or silent is held where it stands.

An industrial arm's drives do not go on applying a dead controller's last torques: they stop the arm and hold
it (a category 2 stop: the motors powered, the joints held at standstill). The plant does the same for an
arm whose controller's liveliness token went, or whose torques have not come for BRAKE_AFTER_TICKS ticks:
from then on that arm's torques are its own gravity and Coriolis terms plus a stiff joint-space hold, scaled by
its inertia, of a posture that glides to rest from where it was (STOP_TIME), until the plant exits.

The hold's integral acts only while one arm is held. Once a second arm of the chain closed through the box is
held too, every hold keeps its integral where it is: two position integrators on one stiff chain fight, and
the squeeze between them drifts without bound; held by proportional and damping terms on the torques they
had, the arms keep it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from clients.plant.plant import Plant

BRAKE_AFTER_TICKS = 20
"""[ticks] of an arm's torques missing in a row before its drives hold it."""
HOLD_KP, HOLD_KV, HOLD_KI = 1.0e4, 200.0, 1.0e5
"""[1/s^2], [1/s], [1/s^3] the hold's joint-space gains, times the arm's inertia matrix: 100 rad/s, critically
damped, with a slow integral that takes out the box's share of weight (kv kp > ki: stable)."""
STOP_TIME = 0.03
"""[s] time constant of the stop (`stop_glide`): the held posture glides from where the arm was, at the speed it
had, to rest, so a moving arm is stopped, not snapped back, and the box is not jolted."""


def stop_glide(t: float, time_constant: float = STOP_TIME) -> tuple[float, float, float, float, float, float]:
    """A stop to rest from speed v0 and acceleration a0 without a jump in either (critically damped): after
    t [s] the position has moved by v0 times the first number [s] plus a0 times the fourth [s^2], the speed is
    v0 times the second plus a0 times the fifth [s], the acceleration v0 times the third [1/s] plus a0 times
    the sixth. With u = t/T: speed v0 (1 + u) exp(-u) + a0 t exp(-u); travel 2 v0 T + a0 T^2 in all."""
    T = time_constant
    u, decay = t / T, np.exp(-t / T)
    return (T * (2.0 - (2.0 + u) * decay), (1.0 + u) * decay, -u * decay / T,
            T * T * (1.0 - (1.0 + u) * decay), t * decay, (1.0 - u) * decay)


class Brakes:
    """Which arms the drives hold, since when and why, and their holding torques [N m]."""

    def __init__(self, plant: Plant):
        self.plant = plant
        n, dof = plant.n_arms, plant.dof
        self.engaged: dict[int, tuple[int, str]] = {}
        """arm index -> (the plant tick the hold began, why)."""
        self._posture = np.zeros((n, dof))  # where the arm was when the hold began [rad]
        self._speed = np.zeros((n, dof))  # and its joint speeds then [rad/s]
        self._acceleration = np.zeros((n, dof))  # and accelerations [rad/s^2]
        self._since = np.zeros(n)  # [s] of holding
        self._integral = np.zeros((n, dof))
        self._taken_over: list[np.ndarray | None] = [None] * n  # the last torques, until the first hold's
        self._inertia = np.zeros((plant.model.nv, plant.model.nv))

    def engage(self, arm: int, reason: str, torques: np.ndarray | None = None) -> None:
        """Hold arm `arm` where it stands from now on (nothing if it is held already). torques: the last ones
        applied to it [N m], which the hold takes over without a jump (its integral starts where they leave it:
        the arm's push on the box and its share of the box's weight stay); None: from gravity alone."""
        if arm in self.engaged:
            return
        data = self.plant.data
        self._posture[arm] = data.qpos[self.plant.qpos_adr[arm]]
        self._speed[arm] = data.qvel[self.plant.dof_adr[arm]]
        self._acceleration[arm] = data.qacc[self.plant.dof_adr[arm]]
        self._since[arm] = 0.0
        self._integral[arm] = 0.0
        self._taken_over[arm] = None if torques is None else np.array(torques, dtype=float)
        self.engaged[arm] = (self.plant.tick, reason)

    def torques(self, arm: int) -> np.ndarray:
        """The holding torques of a held arm for the coming period, from the simulation's state now."""
        plant, data = self.plant, self.plant.data
        dofs, period = plant.dof_adr[arm], plant.config.control_period
        v0, a0 = self._speed[arm], self._acceleration[arm]
        travel, speed, acceleration, travel_a, speed_a, acceleration_a = stop_glide(self._since[arm])
        target = self._posture[arm] + v0 * travel + a0 * travel_a
        error = target - data.qpos[plant.qpos_adr[arm]]
        if len(self.engaged) == 1:
            self._integral[arm] += error * period
        self._since[arm] += period
        mujoco.mj_fullM(plant.model, data, self._inertia)
        inertia = self._inertia[np.ix_(dofs, dofs)]
        glide_acceleration = v0 * acceleration + a0 * acceleration_a
        if self._taken_over[arm] is not None:  # bumpless: at t = 0 the command below gives the last torques
            static = self._taken_over[arm] - data.qfrc_bias[dofs] - inertia @ glide_acceleration
            self._integral[arm] = np.linalg.solve(inertia, static) / HOLD_KI
            self._taken_over[arm] = None
        command = (glide_acceleration + HOLD_KP * error
                   + HOLD_KV * (v0 * speed + a0 * speed_a - data.qvel[dofs]) + HOLD_KI * self._integral[arm])
        return data.qfrc_bias[dofs] + inertia @ command

    def report(self, names: list[str]) -> dict:
        """{arm name: {"tick": ..., "reason": ...}} of the arms held."""
        return {names[k]: {"tick": tick, "reason": reason} for k, (tick, reason) in sorted(self.engaged.items())}
