"""What crosses the service's boundary each cycle: arm states in, arm setpoints out (world frame, SI units)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ArmState:
    """One arm as its robot controller reports it.

    pose (4x4): grasp frame in the world; twist [m/s; rad/s]; wrench [N; N m]:
    the claw's measured push on the object at the grasp point; torque_map (6x6)
    J^T, and torque_low/high [N m]: the joint torques left for a grasp wrench F
    are torque_low <= J^T F <= torque_high (the limits minus what the motion needs).
    """

    pose: np.ndarray
    twist: np.ndarray
    wrench: np.ndarray
    torque_map: np.ndarray
    torque_low: np.ndarray
    torque_high: np.ndarray


@dataclass(frozen=True)
class ArmSetpoint:
    """The service's command to one arm: grasp-frame pose (4x4), twist, acceleration, and grasp wrench F_Ci^d."""

    pose: np.ndarray
    twist: np.ndarray
    acceleration: np.ndarray
    wrench: np.ndarray
