"""What crosses the service's boundary each cycle: arm states in, arm setpoints out (world frame, SI units).

Each is also one vector (`vector()`, `from_vector()`: poses as 4x4 matrices, row by row) and its message
body (`wire_body()`, `from_wire_body()`; service/wire/protocol.py): poses as position and a unit quaternion
[w, x, y, z], the layout the compiled graphs read (the service's cycle graph the states', a robot's command
graph the setpoint's; each turns the quaternion in the graph). A value a graph made carries its body
(`wire`); otherwise one compiled call converts (the quaternion both ways, J^T's order), 2-3 us where the
numpy conversion cost 27-29 us a message; the values equal models.so3's conversions (a -0.0 may come out
as 0.0; the rotation to 4.4e-16). Named tuples, not frozen dataclasses: as immutable, and built in a
quarter of the time (0.5 against 1.9 us). A state or setpoint changed with `_replace` keeps its `wire`:
give `wire=None` with the change, or the graphs read the old numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from service.codegen.symbolic import (
    SX,
    Compiled,
    native,
    pose_sx,
    quaternion_sx,
    rotation_from_quaternion_sx,
    rows_flat,
    rows_matrix,
)
from service.wire.protocol import Kind, field_slice, message_floats

ARM_STATE_SIZE = 76
"""Numbers in `ArmState.vector()`."""


class ArmState(NamedTuple):
    """One arm as its robot controller reports it.

    pose (4x4): grasp frame in the world; twist [m/s; rad/s]; wrench [N; N m]:
    the claw's measured push on the object at the grasp point; torque_map (6x6)
    J^T, and torque_low/high [N m]: the joint torques left for a grasp wrench F
    are torque_low <= J^T F <= torque_high (the limits minus what the motion needs).
    packed: the same as one vector (ARM_STATE_SIZE, `vector()`'s layout) when the fields are views of it;
    wire: the same as the ARM_STATE message's body, when it came with it (a robot controller's graph computes
    both; a decoded state keeps its body).
    """

    pose: np.ndarray
    twist: np.ndarray
    wrench: np.ndarray
    torque_map: np.ndarray
    torque_low: np.ndarray
    torque_high: np.ndarray
    packed: np.ndarray | None = None
    wire: np.ndarray | None = None

    @classmethod
    def from_vector(cls, packed: np.ndarray, wire: np.ndarray | None = None) -> "ArmState":
        """The state whose fields are views of `packed` (ARM_STATE_SIZE numbers in `vector()`'s layout);
        wire: its message body, if the caller has it."""
        return cls(packed[:16].reshape(4, 4), packed[16:22], packed[22:28], packed[28:64].reshape(6, 6).T,
                   packed[64:70], packed[70:76], packed, wire)

    def vector(self) -> np.ndarray:
        """The state as one vector (what the fast path reads, called on its own): the pose row by row (16), twist,
        wrench, J^T column by column (36: J row by row), torque_low, torque_high."""
        if self.packed is not None:
            return self.packed
        return np.concatenate((self.pose.ravel(), self.twist, self.wrench, self.torque_map.T.ravel(),
                               self.torque_low, self.torque_high))

    def wire_body(self) -> np.ndarray:
        """The ARM_STATE message's body (protocol FIELDS order: pose as position and quaternion, J^T row by row)."""
        if self.wire is not None:
            return self.wire
        return _codec("state_to_wire")(self.vector())

    @classmethod
    def from_wire_body(cls, body: np.ndarray) -> "ArmState":
        """The state of an ARM_STATE message's body (Message.body), which it keeps as `wire`."""
        return cls.from_vector(_codec("state_from_wire")(body), body)


class StatesOfBodies(Sequence):
    """The ArmStates of ARM_STATE message bodies, each made when first read: a service process's cycle on the
    fast path reads the bodies only (its fused graph takes them as they came), so it makes none."""

    def __init__(self, bodies: Sequence[np.ndarray]):
        self.bodies = bodies
        self._states: list[ArmState | None] = [None] * len(bodies)

    def __len__(self) -> int:
        return len(self.bodies)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        state = self._states[k]
        if state is None:
            state = self._states[k] = ArmState.from_wire_body(self.bodies[k])
        return state


class ArmSetpoint(NamedTuple):
    """The service's command to one arm: grasp-frame pose (4x4), twist, acceleration, and grasp wrench F_Ci^d.

    packed: the same as one vector (ARM_SETPOINT_SIZE, `vector()`'s layout) when the fields are views of it;
    wire: the same as the ARM_SETPOINT message's body, the layout the robot controller's graph reads, when it
    came with it (the service's cycle graph computes both; a decoded setpoint keeps its body).
    """

    pose: np.ndarray
    twist: np.ndarray
    acceleration: np.ndarray
    wrench: np.ndarray
    packed: np.ndarray | None = None
    wire: np.ndarray | None = None

    @classmethod
    def from_vector(cls, packed: np.ndarray, wire: np.ndarray | None = None) -> "ArmSetpoint":
        """The setpoint whose fields are views of `packed` (ARM_SETPOINT_SIZE numbers in `vector()`'s layout);
        wire: its message body, if the caller has it."""
        return cls(packed[:16].reshape(4, 4), packed[16:22], packed[22:28], packed[28:34], packed, wire)

    def vector(self) -> np.ndarray:
        """The setpoint as one vector: the pose row by row (16),
        twist, acceleration, wrench."""
        if self.packed is not None:
            return self.packed
        return np.concatenate((self.pose.ravel(), self.twist, self.acceleration, self.wrench))

    def wire_body(self) -> np.ndarray:
        """The ARM_SETPOINT message's body (protocol FIELDS order: pose as position and quaternion)."""
        if self.wire is not None:
            return self.wire
        return _codec("setpoint_to_wire")(self.vector())

    @classmethod
    def from_wire_body(cls, body: np.ndarray) -> "ArmSetpoint":
        """The setpoint of an ARM_SETPOINT message's body (Message.body), which it keeps as `wire`."""
        return cls.from_vector(_codec("setpoint_from_wire")(body), body)


ARM_SETPOINT_SIZE = 34
"""Numbers in `ArmSetpoint.vector()`."""
ARM_STATE_WIRE_SIZE = message_floats(Kind.ARM_STATE)
ARM_SETPOINT_WIRE_SIZE = message_floats(Kind.ARM_SETPOINT)
"""Numbers in the ARM_STATE and ARM_SETPOINT messages' bodies (service/wire/protocol.py FIELDS)."""
SETPOINT_WIRE_WRENCH = field_slice(Kind.ARM_SETPOINT, "wrench")
"""The grasp wrench F_Ci^d in an ARM_SETPOINT body."""


def pose_wire_sx(pose: SX) -> SX:
    """A pose (4x4) as it travels: position, then the unit quaternion [w, x, y, z]."""
    return ca.vertcat(pose[:3, 3], quaternion_sx(pose[:3, :3]))


def _pose_rows_sx(wire: SX) -> SX:
    rotation = rotation_from_quaternion_sx(wire[3:7])
    return rows_flat(ca.vertcat(ca.horzcat(rotation, wire[:3]), ca.DM([[0.0, 0.0, 0.0, 1.0]])))


def state_wire_sx(v: SX) -> SX:
    """ArmState.vector() (ARM_STATE_SIZE) -> the ARM_STATE body, as a graph (J row by row in, J^T out)."""
    return ca.vertcat(pose_wire_sx(pose_sx(v[:16])), v[16:28], rows_flat(rows_matrix(v[28:64], 6, 6).T), v[64:76])


def state_from_wire_sx(body: SX) -> SX:
    """The ARM_STATE body -> ArmState.vector() (ARM_STATE_SIZE), as a graph (J^T row by row in, J out)."""
    return ca.vertcat(_pose_rows_sx(body[:7]), body[7:19], rows_flat(rows_matrix(body[19:55], 6, 6).T), body[55:67])


def setpoint_from_wire_sx(body: SX) -> SX:
    """The ARM_SETPOINT body -> ArmSetpoint.vector() (ARM_SETPOINT_SIZE), as a graph."""
    return ca.vertcat(_pose_rows_sx(body[:7]), body[7:25])


def _codec_function(name: str) -> ca.Function:
    if name == "state_to_wire":
        v = SX.sym("state", ARM_STATE_SIZE)
        out = state_wire_sx(v)
    elif name == "state_from_wire":
        v = SX.sym("body", ARM_STATE_WIRE_SIZE)
        out = state_from_wire_sx(v)
    elif name == "setpoint_to_wire":
        v = SX.sym("setpoint", ARM_SETPOINT_SIZE)
        out = ca.vertcat(pose_wire_sx(pose_sx(v[:16])), v[16:34])
    else:
        v = SX.sym("body", ARM_SETPOINT_WIRE_SIZE)
        out = setpoint_from_wire_sx(v)
    return ca.Function(f"wire_{name}", [v], [out])


def prepare_wire_codecs() -> None:
    """Build the four conversions now (compiled once per machine, loaded once per process): a process calls it
    before it joins a cell, so that its first message does not wait for a compiler."""
    for name in ("state_to_wire", "state_from_wire", "setpoint_to_wire", "setpoint_from_wire"):
        _codec(name)


@lru_cache(maxsize=None)
def _codec(name: str):
    """One of the four conversions, compiled once per process: a vector in, a fresh vector out."""
    compiled = Compiled(native(_codec_function(name)))
    size = compiled.function.nnz_in(0)
    head, out = compiled.head, compiled.outputs[0]

    def convert(values: np.ndarray) -> np.ndarray:
        if values.shape != (size,):
            raise ValueError(f"{name}: expected {size} numbers, got shape {values.shape}")
        head[...] = values  # one input: a copy into it, where concatenate costs 1.3 us
        compiled.run()
        return out.copy()

    return convert
