"""What crosses the service's boundary each cycle: arm states in, arm setpoints out (world frame, SI units).

Each has `wire()` (the protocol's named fields, see service/protocol.py) and `from_wire()`; poses travel
as position and a unit quaternion [w, x, y, z]. Named tuples, not frozen dataclasses: as immutable, and
built in a quarter of the time (0.5 against 1.9 us, several times per cycle).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from models.so3 import pose_from_position_quaternion, quaternion_from_matrix


def pose_to_wire(pose: np.ndarray) -> np.ndarray:
    """4x4 pose -> [x, y, z, qw, qx, qy, qz]."""
    return np.concatenate([pose[:3, 3], quaternion_from_matrix(pose[:3, :3])])


def pose_from_wire(values: np.ndarray) -> np.ndarray:
    """[x, y, z, qw, qx, qy, qz] -> 4x4 pose."""
    return pose_from_position_quaternion(values)


ARM_STATE_SIZE = 76
"""Numbers in `ArmState.vector()`."""


class ArmState(NamedTuple):
    """One arm as its robot controller reports it.

    pose (4x4): grasp frame in the world; twist [m/s; rad/s]; wrench [N; N m]:
    the claw's measured push on the object at the grasp point; torque_map (6x6)
    J^T, and torque_low/high [N m]: the joint torques left for a grasp wrench F
    are torque_low <= J^T F <= torque_high (the limits minus what the motion needs).
    packed: the same as one vector (ARM_STATE_SIZE, `vector()`'s layout) when the fields are views of it.
    """

    pose: np.ndarray
    twist: np.ndarray
    wrench: np.ndarray
    torque_map: np.ndarray
    torque_low: np.ndarray
    torque_high: np.ndarray
    packed: np.ndarray | None = None

    @classmethod
    def from_vector(cls, packed: np.ndarray) -> "ArmState":
        """The state whose fields are views of `packed` (ARM_STATE_SIZE numbers in `vector()`'s layout)."""
        return cls(packed[:16].reshape(4, 4), packed[16:22], packed[22:28], packed[28:64].reshape(6, 6).T,
                   packed[64:70], packed[70:76], packed)

    def vector(self) -> np.ndarray:
        """The state as one vector, as the service's cycle graph reads it: the pose row by row (16), twist,
        wrench, J^T column by column (36: J row by row), torque_low, torque_high."""
        if self.packed is not None:
            return self.packed
        return np.concatenate((self.pose.ravel(), self.twist, self.wrench, self.torque_map.T.ravel(),
                               self.torque_low, self.torque_high))

    def wire(self) -> dict:
        return {"pose": pose_to_wire(self.pose), "twist": self.twist, "wrench": self.wrench,
                "torque_map": self.torque_map, "torque_low": self.torque_low, "torque_high": self.torque_high}

    @classmethod
    def from_wire(cls, values: dict) -> "ArmState":
        return cls(pose_from_wire(values["pose"]), values["twist"], values["wrench"],
                   values["torque_map"].reshape(6, 6), values["torque_low"], values["torque_high"])


class ArmSetpoint(NamedTuple):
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
