"""Sensor models of the plant: joint encoders, wrist force/torque sensors, the wall contact sensor.

Each reading is the simulation's true value, then (when enabled) a bias drawn
once per run, white noise drawn every tick, and quantization, all from one
seeded generator. Disabled, the readings are exact.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class SensorConfig(BaseModel):
    """Imperfections of every sensor. Standard deviations and steps are per reading."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(default=True, description="off: every reading is exact")
    seed: int = Field(default=0, ge=0, description="seed of the sensors' random generator")
    encoder_step: float = Field(
        default=2 * np.pi / 2**17 / 100, ge=0.0, le=0.01, description="[rad] 17-bit motor encoder through 100:1 gearing"
    )
    velocity_noise: float = Field(default=2e-4, ge=0.0, le=0.1, description="[rad/s] std")
    force_noise: float = Field(default=0.05, ge=0.0, le=5.0, description="[N] std")
    torque_noise: float = Field(default=0.002, ge=0.0, le=0.5, description="[N m] std")
    force_bias: float = Field(default=0.05, ge=0.0, le=5.0, description="[N] std of the per-run bias")
    torque_bias: float = Field(default=0.002, ge=0.0, le=0.5, description="[N m] std of the per-run bias")
    force_step: float = Field(default=1.0 / 80.0, ge=0.0, le=1.0, description="[N] resolution")
    torque_step: float = Field(default=1.0 / 2000.0, ge=0.0, le=0.1, description="[N m] resolution")
    contact_noise: float = Field(default=0.05, ge=0.0, le=5.0, description="[N] std of the wall sensor")

    @classmethod
    def exact(cls) -> SensorConfig:
        """Readings equal to the simulation's true values."""
        return cls(enabled=False)


class SensorFrame(NamedTuple):
    """What the plant's sensors report after one control period.

    q [rad], dq [rad/s]: (n_arms, dof). wrench_sensor: (n_arms, 6) the wrench
    [N; N m] that the claw exerts on the flange, in the sensor frame (DH frame 6),
    at its origin. contact_force [N]: the wall's normal push on the box, as a
    load cell reads it (noise around 0 off the wall; exactly 0 without a wall).
    readings: (n_arms, 2 dof + 6), each arm's q, dq and wrench_sensor in one row (the others are views of it).
    A NamedTuple: immutable and cheap to make once per millisecond.
    """

    tick: int
    time: float
    q: np.ndarray
    dq: np.ndarray
    wrench_sensor: np.ndarray
    contact_force: float
    readings: np.ndarray


NOISE_BATCH = 256
"""Ticks of noise drawn at once: one generator call per quarter second, not one per tick."""

FINEST_STEP = 1e-12
"""Resolution of a channel configured without quantization (step 0) [its unit].

Every channel is rounded in one vector operation; 1e-12 is far below any
precision that matters and well within float64's exact range for these values.
"""


class SensorModel:
    """Turns true values into readings; owns the seeded generator and the per-run biases.

    Works on the arms' raw blocks [q (dof) | dq (dof) | wrench (6)] stacked as
    (n_arms, 2*dof + 6). Noise, with the bias folded in, is drawn NOISE_BATCH
    ticks at a time, so a reading is four vector operations; it runs every
    millisecond.
    """

    def __init__(self, config: SensorConfig, n_arms: int, dof: int, raw_sign: np.ndarray | None = None):
        self.config = config
        self.n_arms, self.dof = n_arms, dof
        c = config
        width = 2 * dof + 6
        force, torque = slice(2 * dof, 2 * dof + 3), slice(2 * dof + 3, width)
        self._std = np.zeros(width)
        self._std[dof : 2 * dof] = c.velocity_noise
        self._std[force], self._std[torque] = c.force_noise, c.torque_noise
        self._bias_std = np.zeros(width)
        self._bias_std[force], self._bias_std[torque] = c.force_bias, c.torque_bias
        step = np.full(width, FINEST_STEP)
        step[:dof] = c.encoder_step or FINEST_STEP
        step[force] = c.force_step or FINEST_STEP
        step[torque] = c.torque_step or FINEST_STEP
        self._step = step
        # raw_sign flips channels whose raw value has the opposite sign convention
        self._sign = np.ones(width) if raw_sign is None else np.asarray(raw_sign, dtype=float)
        self._signed_inv_step = self._sign / step
        self.noise = np.zeros((NOISE_BATCH, n_arms, width))
        """Noise of NOISE_BATCH readings, bias folded in, in the raw convention; refilled in place."""
        self.reset()

    def reset(self) -> None:
        """New generator from the seed and new biases: a run's readings repeat exactly."""
        self.rng = np.random.default_rng(self.config.seed)
        self.bias = self.rng.standard_normal((self.n_arms, self._std.size)) * self._bias_std
        self._next = NOISE_BATCH

    def _refill(self) -> None:
        shape = (NOISE_BATCH, self.n_arms, self._std.size)
        # noise and bias are drawn in reading convention; stored in raw convention, in place (the plant's C
        # step holds the buffer's address)
        np.multiply(self.bias + self._std * self.rng.standard_normal(shape), self._sign, out=self.noise)
        self._contact_noise = self.config.contact_noise * self.rng.standard_normal(NOISE_BATCH)
        self._next = 0

    def noise_row(self) -> int:
        """The row of `noise` for the next reading (drawing a new batch when the last is used up); -1 when off.

        The row is taken by `advance()`, once the reading is made.
        """
        if not self.config.enabled:
            return -1
        if self._next == NOISE_BATCH:
            self._refill()
        return self._next

    def advance(self) -> None:
        """The noise row of this reading is used."""
        self._next += 1

    @property
    def signed_inv_step(self) -> np.ndarray:
        """Per channel of a raw block: sign / quantization step [1/unit]."""
        return self._signed_inv_step

    @property
    def step(self) -> np.ndarray:
        """Per channel of a raw block: quantization step [unit]."""
        return self._step

    @property
    def sign(self) -> np.ndarray:
        """Per channel of a raw block: +1, or -1 where the raw value has the reading's opposite sign."""
        return self._sign

    def read(self, tick: int, time: float, raw: np.ndarray, contact_force: float | None) -> SensorFrame:
        """A SensorFrame from the true raw blocks (n_arms, 2*dof + 6) and wall force (None: no wall).

        The frame owns its arrays: it never changes after it is made.
        """
        i = self.noise_row()
        if i < 0:
            y = raw * self._sign
            contact = 0.0 if contact_force is None else float(contact_force)
        else:
            y = raw + self.noise[i]
            y *= self._signed_inv_step
            np.rint(y, out=y)
            y *= self._step
            contact = 0.0 if contact_force is None else float(contact_force + self._contact_noise[i])
            self.advance()
        return self.frame(tick, time, y, contact)

    def frame(self, tick: int, time: float, y: np.ndarray, contact: float) -> SensorFrame:
        """The SensorFrame over readings `y` (n_arms, 2*dof + 6), which it then owns."""
        dof = self.dof
        return SensorFrame(tick, time, y[:, :dof], y[:, dof : 2 * dof], y[:, 2 * dof :], contact, y)
