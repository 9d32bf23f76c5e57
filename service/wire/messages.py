"""What crosses the service's boundary each cycle: arm states in, arm setpoints out (world frame, SI units).

Each is also one vector (`vector()`, `from_vector()`: poses as 4x4 matrices, row by row) and its message
body (`wire_body()`, `from_wire_body()`; service/wire/protocol.py): poses as position and a unit quaternion
[w, x, y, z], the layout the compiled graphs read (the service's cycle graph the states', a robot's command
graph the setpoint's; each turns the quaternion in the graph). A value a graph made carries its body
(`wire`); otherwise one compiled call converts (the quaternion both ways, J^T's order), far cheaper than a
numpy conversion; the values equal models.so3's conversions (a -0.0 may come out as 0.0; the rotation to
4.4e-16). Named tuples, not frozen dataclasses: as immutable, and much cheaper to build. A state or
setpoint changed with `_replace` keeps its `wire`: give `wire=None` with the change, or the graphs read the
old numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from service.codegen.layout import Layout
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
from service.wire.protocol import LAYOUTS, Kind

ARM_STATE = Layout((("pose", 16), ("twist", 6), ("wrench", 6), ("torque_map", 36), ("torque_low", 6),
                    ("torque_high", 6)), "arm state")
"""`ArmState.vector()`: the pose row by row, twist, wrench, J^T column by column (J row by row), torque_low,
torque_high (ArmState's fields, in its units)."""
ARM_SETPOINT = Layout((("pose", 16), ("twist", 6), ("acceleration", 6), ("wrench", 6)), "arm setpoint")
"""`ArmSetpoint.vector()`: the pose row by row, twist, acceleration, grasp wrench (ArmSetpoint's fields)."""
ARM_STATE_WIRE, ARM_SETPOINT_WIRE = LAYOUTS[Kind.ARM_STATE], LAYOUTS[Kind.ARM_SETPOINT]
"""The ARM_STATE and ARM_SETPOINT messages' bodies (service/wire/protocol.py FIELDS)."""
POSE_WIRE = Layout((("position", 3), ("quaternion", 4)), "pose as it travels")
"""A pose in a message body: position [m], then the unit quaternion [w, x, y, z]."""
ARM_STATE_SIZE, ARM_SETPOINT_SIZE = ARM_STATE.size, ARM_SETPOINT.size
"""Numbers in `ArmState.vector()` and `ArmSetpoint.vector()`."""
ARM_STATE_WIRE_SIZE, ARM_SETPOINT_WIRE_SIZE = ARM_STATE_WIRE.size, ARM_SETPOINT_WIRE.size
"""Numbers in the ARM_STATE and ARM_SETPOINT messages' bodies."""
SETPOINT_WIRE_WRENCH = ARM_SETPOINT_WIRE["wrench"]
"""The grasp wrench F_Ci^d in an ARM_SETPOINT body."""
_STATE_PARTS, _SETPOINT_PARTS = ARM_STATE.cut, ARM_SETPOINT.cut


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
    def from_vector(cls, packed: np.ndarray, wire: np.ndarray | None = None) -> ArmState:
        """The state whose fields are views of `packed` (ARM_STATE_SIZE numbers in `vector()`'s layout);
        wire: its message body, if the caller has it."""
        pose, twist, wrench, torque_map, low, high = _STATE_PARTS(packed)
        return cls(pose.reshape(4, 4), twist, wrench, torque_map.reshape(6, 6).T, low, high, packed, wire)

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
    def from_wire_body(cls, body: np.ndarray) -> ArmState:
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
    def from_vector(cls, packed: np.ndarray, wire: np.ndarray | None = None) -> ArmSetpoint:
        """The setpoint whose fields are views of `packed` (ARM_SETPOINT_SIZE numbers in `vector()`'s layout);
        wire: its message body, if the caller has it."""
        pose, twist, acceleration, wrench = _SETPOINT_PARTS(packed)
        return cls(pose.reshape(4, 4), twist, acceleration, wrench, packed, wire)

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
    def from_wire_body(cls, body: np.ndarray) -> ArmSetpoint:
        """The setpoint of an ARM_SETPOINT message's body (Message.body), which it keeps as `wire`."""
        return cls.from_vector(_codec("setpoint_from_wire")(body), body)


def pose_wire_sx(pose: SX) -> SX:
    """A pose (4x4) as it travels (POSE_WIRE): position, then the unit quaternion [w, x, y, z]."""
    return POSE_WIRE.vertcat(position=pose[:3, 3], quaternion=quaternion_sx(pose[:3, :3]))


def _pose_rows_sx(wire: SX) -> SX:
    pose = POSE_WIRE.split(wire)
    rotation = rotation_from_quaternion_sx(pose["quaternion"])
    return rows_flat(ca.vertcat(ca.horzcat(rotation, pose["position"]), ca.DM([[0.0, 0.0, 0.0, 1.0]])))


def _transposed_sx(flat: SX) -> SX:
    """A 6x6 matrix's entries row by row -> its transpose's (J row by row <-> J^T row by row)."""
    return rows_flat(rows_matrix(flat, 6, 6).T)


def state_wire_sx(v: SX) -> SX:
    """ArmState.vector() (ARM_STATE) -> the ARM_STATE body (ARM_STATE_WIRE), as a graph (J row by row in, J^T
    out)."""
    state = ARM_STATE.split(v)
    return ARM_STATE_WIRE.vertcat(**(state | {"pose": pose_wire_sx(pose_sx(state["pose"])),
                                              "torque_map": _transposed_sx(state["torque_map"])}))


def state_from_wire_sx(body: SX) -> SX:
    """The ARM_STATE body (ARM_STATE_WIRE) -> ArmState.vector() (ARM_STATE), as a graph (J^T row by row in, J
    out)."""
    wire = ARM_STATE_WIRE.split(body)
    return ARM_STATE.vertcat(**(wire | {"pose": _pose_rows_sx(wire["pose"]),
                                        "torque_map": _transposed_sx(wire["torque_map"])}))


def setpoint_wire_sx(v: SX) -> SX:
    """ArmSetpoint.vector() (ARM_SETPOINT) -> the ARM_SETPOINT body (ARM_SETPOINT_WIRE), as a graph."""
    setpoint = ARM_SETPOINT.split(v)
    return ARM_SETPOINT_WIRE.vertcat(**(setpoint | {"pose": pose_wire_sx(pose_sx(setpoint["pose"]))}))


def setpoint_from_wire_sx(body: SX) -> SX:
    """The ARM_SETPOINT body (ARM_SETPOINT_WIRE) -> ArmSetpoint.vector() (ARM_SETPOINT), as a graph."""
    wire = ARM_SETPOINT_WIRE.split(body)
    return ARM_SETPOINT.vertcat(**(wire | {"pose": _pose_rows_sx(wire["pose"])}))


def _codec_function(name: str) -> ca.Function:
    if name == "state_to_wire":
        v = SX.sym("state", ARM_STATE_SIZE)
        out = state_wire_sx(v)
    elif name == "state_from_wire":
        v = SX.sym("body", ARM_STATE_WIRE_SIZE)
        out = state_from_wire_sx(v)
    elif name == "setpoint_to_wire":
        v = SX.sym("setpoint", ARM_SETPOINT_SIZE)
        out = setpoint_wire_sx(v)
    else:
        v = SX.sym("body", ARM_SETPOINT_WIRE_SIZE)
        out = setpoint_from_wire_sx(v)
    return ca.Function(f"wire_{name}", [v], [out])


def prepare_wire_codecs() -> None:
    """Build the four conversions now (compiled once per machine, loaded once per process): a process calls it
    before it joins a cell, so that its first message does not wait for a compiler."""
    for name in ("state_to_wire", "state_from_wire", "setpoint_to_wire", "setpoint_from_wire"):
        _codec(name)


@cache
def _codec(name: str):
    """One of the four conversions, compiled once per process: a vector in, a fresh vector out."""
    compiled = Compiled(native(_codec_function(name)))
    size = compiled.function.nnz_in(0)
    head, out = compiled.head, compiled.outputs[0]

    def convert(values: np.ndarray) -> np.ndarray:
        if values.shape != (size,):
            raise ValueError(f"{name}: expected {size} numbers, got shape {values.shape}")
        head[...] = values  # one input: a copy into it, cheaper than a concatenate
        compiled.run()
        return out.copy()

    return convert
