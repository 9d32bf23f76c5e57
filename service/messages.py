"""What crosses the service's boundary each cycle: arm states in, arm setpoints out (world frame, SI units).

Each has `wire()` (the protocol's named fields, see service/protocol.py) and `from_wire()`; poses travel
as position and a unit quaternion [w, x, y, z].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.so3 import pose_from_position_quaternion, quaternion_from_matrix


def pose_to_wire(pose: np.ndarray) -> np.ndarray:
    """4x4 pose -> [x, y, z, qw, qx, qy, qz]."""
    return np.concatenate([pose[:3, 3], quaternion_from_matrix(pose[:3, :3])])


def pose_from_wire(values: np.ndarray) -> np.ndarray:
    """[x, y, z, qw, qx, qy, qz] -> 4x4 pose."""
    return pose_from_position_quaternion(values)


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

    def wire(self) -> dict:
        return {"pose": pose_to_wire(self.pose), "twist": self.twist, "wrench": self.wrench,
                "torque_map": self.torque_map, "torque_low": self.torque_low, "torque_high": self.torque_high}

    @classmethod
    def from_wire(cls, values: dict) -> "ArmState":
        return cls(pose_from_wire(values["pose"]), values["twist"], values["wrench"],
                   values["torque_map"].reshape(6, 6), values["torque_low"], values["torque_high"])


@dataclass(frozen=True)
class ArmSetpoint:
    """The service's command to one arm: grasp-frame pose (4x4), twist, acceleration, and grasp wrench F_Ci^d."""

    pose: np.ndarray
    twist: np.ndarray
    acceleration: np.ndarray
    wrench: np.ndarray

    def wire(self) -> dict:
        return {"pose": pose_to_wire(self.pose), "twist": self.twist, "acceleration": self.acceleration,
                "wrench": self.wrench}

    @classmethod
    def from_wire(cls, values: dict) -> "ArmSetpoint":
        return cls(pose_from_wire(values["pose"]), values["twist"], values["acceleration"], values["wrench"])
