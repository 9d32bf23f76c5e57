"""The drives' standstill hold: an arm whose controller is gone or silent is held where it stands.

An industrial arm's drives do not go on applying a dead controller's last torques: they stop the arm and hold
it (a category 2 stop: the motors powered, the joints held at standstill). The plant does the same for an
arm whose controller's liveliness token went, or whose torques have not come for BRAKE_AFTER_TICKS ticks:
from then on that arm's torques are its own gravity and Coriolis terms plus a stiff joint-space hold, scaled by
its inertia, of a posture that glides to rest from where it was (STOP_TIME), until the plant exits.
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
STOP_TIME = 0.02
"""[s] time constant of the stop: the held posture glides from where the arm was, at the speed it had, to rest
(q_b + dq_b T (1 - exp(-t / T))), so a moving arm is stopped, not snapped back, and the box is not jolted."""


class Brakes:
    """Which arms the drives hold, since when and why, and their holding torques [N m]."""

    def __init__(self, plant: Plant):
        self.plant = plant
        n, dof = plant.n_arms, plant.dof
        self.engaged: dict[int, tuple[int, str]] = {}
        """arm index -> (the plant tick the hold began, why)."""
        self._posture = np.zeros((n, dof))  # where the arm was when the hold began [rad]
        self._speed = np.zeros((n, dof))  # and its joint speeds then [rad/s]
        self._since = np.zeros(n)  # [s] of holding
        self._integral = np.zeros((n, dof))
        self._inertia = np.zeros((plant.model.nv, plant.model.nv))

    def engage(self, arm: int, reason: str) -> None:
        """Hold arm `arm` where it stands from now on (nothing if it is held already)."""
        if arm in self.engaged:
            return
        data = self.plant.data
        self._posture[arm] = data.qpos[self.plant.qpos_adr[arm]]
        self._speed[arm] = data.qvel[self.plant.dof_adr[arm]]
        self._since[arm] = 0.0
        self._integral[arm] = 0.0
        self.engaged[arm] = (self.plant.tick, reason)

    def torques(self, arm: int) -> np.ndarray:
        """The holding torques of a held arm for the coming period, from the simulation's state now."""
        plant, data = self.plant, self.plant.data
        dofs, period = plant.dof_adr[arm], plant.config.control_period
        decay = np.exp(-self._since[arm] / STOP_TIME)
        target = self._posture[arm] + self._speed[arm] * STOP_TIME * (1.0 - decay)
        error = target - data.qpos[plant.qpos_adr[arm]]
        self._integral[arm] += error * period
        self._since[arm] += period
        mujoco.mj_fullM(plant.model, data, self._inertia)
        inertia = self._inertia[np.ix_(dofs, dofs)]
        command = (HOLD_KP * error + HOLD_KV * (self._speed[arm] * decay - data.qvel[dofs])
                   + HOLD_KI * self._integral[arm])
        return data.qfrc_bias[dofs] + inertia @ command

    def report(self, names: list[str]) -> dict:
        """{arm name: {"tick": ..., "reason": ...}} of the arms held."""
        return {names[k]: {"tick": tick, "reason": reason} for k, (tick, reason) in sorted(self.engaged.items())}
