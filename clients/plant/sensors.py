"""Sensor models of the plant: joint encoders, wrist force/torque sensors, the wall contact sensor.

Each reading is the simulation's true value, then (when enabled) a bias drawn
once per run, white noise drawn every tick, and quantization, all from one
seeded generator. Disabled, the readings are exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class SensorConfig(BaseModel):
    """Imperfections of every sensor. Standard deviations and steps are per reading."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(default=True, description="off: every reading is exact")
    seed: int = Field(default=0, ge=0, description="seed of the sensors' random generator")
    encoder_step: float = Field(default=2 * np.pi / 2**17, ge=0.0, le=0.01, description="[rad] 17-bit encoder")
    velocity_noise: float = Field(default=2e-4, ge=0.0, le=0.1, description="[rad/s] std")
    force_noise: float = Field(default=0.05, ge=0.0, le=5.0, description="[N] std")
    torque_noise: float = Field(default=0.002, ge=0.0, le=0.5, description="[N m] std")
    force_bias: float = Field(default=0.05, ge=0.0, le=5.0, description="[N] std of the per-run bias")
    torque_bias: float = Field(default=0.002, ge=0.0, le=0.5, description="[N m] std of the per-run bias")
    force_step: float = Field(default=1.0 / 80.0, ge=0.0, le=1.0, description="[N] resolution")
    torque_step: float = Field(default=1.0 / 2000.0, ge=0.0, le=0.1, description="[N m] resolution")
    contact_noise: float = Field(default=0.05, ge=0.0, le=5.0, description="[N] std of the wall sensor")

    @classmethod
    def exact(cls) -> "SensorConfig":
        """Readings equal to the simulation's true values."""
        return cls(enabled=False)


@dataclass(frozen=True)
class SensorFrame:
    """What the plant's sensors report after one control period.

    q [rad], dq [rad/s]: (n_arms, dof). wrench_sensor: (n_arms, 6) the wrench
    [N; N m] that the claw exerts on the flange, in the sensor frame (DH frame 6),
    at its origin. contact_force [N]: the wall's normal push on the box (0 off
    the wall or without a wall).
    """

    tick: int
    time: float
    q: np.ndarray
    dq: np.ndarray
    wrench_sensor: np.ndarray
    contact_force: float


def _quantize(x: np.ndarray, step: float) -> np.ndarray:
    return np.round(x / step) * step if step > 0 else x


class SensorModel:
    """Turns true values into readings; owns the seeded generator and the per-run biases."""

    def __init__(self, config: SensorConfig, n_arms: int, dof: int):
        self.config = config
        self.n_arms, self.dof = n_arms, dof
        self.reset()

    def reset(self) -> None:
        """New generator from the seed and new biases: a run's readings repeat exactly."""
        c = self.config
        self.rng = np.random.default_rng(c.seed)
        bias_scale = np.array([c.force_bias] * 3 + [c.torque_bias] * 3)
        self.wrench_bias = self.rng.standard_normal((self.n_arms, 6)) * bias_scale if c.enabled else np.zeros((self.n_arms, 6))
        self._wrench_noise = np.array([c.force_noise] * 3 + [c.torque_noise] * 3)

    def read(
        self,
        tick: int,
        time: float,
        q: np.ndarray,
        dq: np.ndarray,
        wrench: np.ndarray,
        contact_force: float | None,
    ) -> SensorFrame:
        """A SensorFrame from true q, dq, sensor wrenches and wall force (None: no wall sensor).

        Arrays are copied: a frame never changes after it is made.
        """
        c = self.config
        has_wall = contact_force is not None
        contact_force = 0.0 if contact_force is None else contact_force
        if not c.enabled:
            return SensorFrame(tick, time, q.copy(), dq.copy(), wrench.copy(), float(contact_force))
        noise = self.rng.standard_normal(self.n_arms * (self.dof + 6) + 1)
        n_dq = self.n_arms * self.dof
        q_read = _quantize(q, c.encoder_step)
        dq_read = dq + c.velocity_noise * noise[:n_dq].reshape(dq.shape)
        w = wrench + self.wrench_bias + self._wrench_noise * noise[n_dq:-1].reshape(wrench.shape)
        w[:, :3] = _quantize(w[:, :3], c.force_step)
        w[:, 3:] = _quantize(w[:, 3:], c.torque_step)
        contact = contact_force + c.contact_noise * noise[-1] if has_wall else 0.0
        return SensorFrame(tick, time, q_read, dq_read, w, contact)
