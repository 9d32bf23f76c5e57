"""A robot controller's messages in C (clients/robot/robot_frames.c): frame in, state message out; setpoint
checked; torques' message out. One call per message instead of the Python codec and two graph calls.

In a running cell each process's own work costs it more than alone (caches evicted between messages,
docs/performance.md); most of a robot controller's was Python around the decode, the two compiled graphs
and the two encodes. The C is the arm's two CasADi graphs as generated code with
the codec around them, built once per machine like the service's graphs (service/codegen/native_code.py); where
it cannot be built (no compiler, TANDEM_NATIVE=0, Pinocchio not in the state graph, a big-endian machine)
the controller keeps its Python path, with the same numbers.
"""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from clients.robot.controller import COMMAND_IN, COMMAND_OUT, STATE_IN, STATE_OUT_TERMS
from service.codegen.native_code import address, native_enabled, shared_library
from service.wire.admission import AHEAD, OLD
from service.wire.bounds import MAX_TIME, QUATERNION_TOLERANCE, BodyBounds, WireBounds
from service.wire.protocol import ARM_PREFIX, HEADER, LAYOUTS, VERSION, Kind, message_size

SOURCE = Path(__file__).with_name("robot_frames.c")

REFUSED = {1: "size", 2: "magic", 3: "version", 4: "kind", 5: "nonfinite", 6: "arm", 10: "range", 11: OLD,
           12: AHEAD}
"""The C checks' codes: protocol.Decoder's reasons, then the sequence window's (service/wire/admission.py)."""
OUT_NONFINITE = 7
"""A state or torque that is not a number: nothing sent (the Python path's encode_body raises)."""
SATURATED = 8
"""A command whose torques were clipped to the limits (its message written)."""
GRAPH_FAILED = 9
"""A graph's generated code returned an error (not expected: CasADi's SX code has none to give)."""

_HEADER_AT = HEADER.size + ARM_PREFIX.size  # where an arm kind's body begins
LAYOUT_DEFINES = {**STATE_IN.defines("STATE_IN"), **STATE_OUT_TERMS.defines("STATE_OUT"),
                  **COMMAND_IN.defines("COMMAND_IN"), **COMMAND_OUT.defines("COMMAND_OUT"),
                  **LAYOUTS[Kind.SENSOR_FRAME].defines("FRAME"), **LAYOUTS[Kind.TORQUE_COMMAND].defines("TORQUE")}
"""The buffers' and messages' layouts as robot_frames.c reads them (Layout.defines: <BUFFER>_<PART>_AT and
_N, nested parts' as <BUFFER>_<PART>_<INNER>_AT): the controller's graphs' and the protocol's own."""


class _Bounds(ctypes.Structure):
    _fields_ = [("center", ctypes.c_void_p), ("half", ctypes.c_void_p), ("quaternion_at", ctypes.c_int32)]


class _Struct(ctypes.Structure):
    _fields_ = [
        ("state_in", ctypes.c_void_p), ("state_out", ctypes.c_void_p), ("command_in", ctypes.c_void_p),
        ("command_out", ctypes.c_void_p), ("iw", ctypes.c_void_p), ("w", ctypes.c_void_p),
        ("state_msg", ctypes.c_void_p), ("torque_msg", ctypes.c_void_p), ("tick", ctypes.c_uint64),
        ("time", ctypes.c_double), ("arm", ctypes.c_int32), ("started", ctypes.c_int32),
        ("sequence", ctypes.c_uint64), ("first", ctypes.c_int64), ("last", ctypes.c_int64),
        ("frame_bounds", _Bounds), ("setpoint_bounds", _Bounds),
    ]



def _source(state: ca.Function, command: ca.Function) -> str:
    """The two graphs' generated C, the layouts as #defines, then robot_frames.c."""
    with tempfile.TemporaryDirectory(prefix="tandem_frames_") as tmp:
        generator = ca.CodeGenerator("robot_frames_graphs.c")
        generator.add(state)
        generator.add(command)
        graphs = Path(generator.generate(tmp + os.sep)).read_text()
    defines = {
        "STATE_FN": state.name(), "COMMAND_FN": command.name(), "PROTOCOL_VERSION": VERSION,
        "MAX_TIME": repr(float(MAX_TIME)), "QUATERNION_TOLERANCE": repr(float(QUATERNION_TOLERANCE)),
        "HEADER_AT": _HEADER_AT, **LAYOUT_DEFINES, "WORK_ARGS": max(state.sz_arg(), command.sz_arg()),
        "WORK_RES": max(state.sz_res(), command.sz_res()),
        **{f"{k.name}_KIND": int(k) for k in (Kind.SENSOR_FRAME, Kind.ARM_STATE, Kind.ARM_SETPOINT,
                                              Kind.TORQUE_COMMAND)},
    }
    return graphs + "\n" + "".join(f"#define {k} {v}\n" for k, v in defines.items()) + SOURCE.read_text()


class NativeFrames:
    """The C path of one arm's controller, sharing its state: the controller's filtered velocities, twist,
    integral, motion torques and the arm model's terms become views of the buffers the C writes, so what
    Python reads of them (the safe hold's pose, say) is current after every call. A controller given a
    NativeFrames is driven through it only (its Python path would start its filter from these buffers).

    frame(payload) -> code (0: the state message is in `state_message`; OUT_NONFINITE: the frame taken, the
    state not a number), setpoint(payload) -> code (0: its
    sequence number in `sequence`), command(setpoint message) -> code (0 or SATURATED: the torques'
    message in `torque_message`); codes REFUSED, OUT_NONFINITE.
    """

    def __init__(self, library: Path, controller, arm: int, bounds: WireBounds):
        lib = ctypes.CDLL(str(library))
        pointer, text, size = ctypes.POINTER(_Struct), ctypes.c_char_p, ctypes.c_long
        self._frame, self._setpoint = lib.tandem_robot_frame, lib.tandem_robot_setpoint
        self._command = lib.tandem_robot_command
        for f, args in ((self._frame, [pointer, text, size]), (self._setpoint, [pointer, text, size]),
                        (self._command, [pointer, text])):
            f.argtypes, f.restype = args, ctypes.c_int
        state, command = controller.state_function, controller.command_function
        self.state_in = np.zeros(state.nnz_in(0))
        self.state_out = np.zeros(state.nnz_out(0))
        self.command_in = np.zeros(command.nnz_in(0))
        self.command_out = np.zeros(command.nnz_out(0))
        self._iw = np.zeros(max(state.sz_iw(), command.sz_iw(), 1), dtype=np.int64)
        self._w = np.zeros(max(state.sz_w(), command.sz_w(), 1))
        self._state_msg = np.zeros(message_size(Kind.ARM_STATE), dtype=np.uint8)
        self._torque_msg = np.zeros(message_size(Kind.TORQUE_COMMAND), dtype=np.uint8)
        state_in, state_out = STATE_IN.views(self.state_in), STATE_OUT_TERMS.views(self.state_out)
        command_in = COMMAND_IN.views(self.command_in)
        started = controller._dq is not None
        if started:
            state_out["filtered_dq"][:] = controller._dq
        state_in["motion_torque"][:] = controller._motion_torque
        command_in["integral"][:] = controller.integral
        command_in["terms"][:] = controller.model.terms
        command_in["twist"][:] = controller._twist
        self._struct = _Struct(*(address(a) for a in (self.state_in, self.state_out, self.command_in,
                                                       self.command_out, self._iw, self._w, self._state_msg,
                                                       self._torque_msg)), 0, 0.0, arm, int(started), 0,
                               0, -1, self._bounds(bounds.of(Kind.SENSOR_FRAME, arm)),
                               self._bounds(bounds.of(Kind.ARM_SETPOINT, arm)))
        self._pointer = ctypes.byref(self._struct)
        # the controller's state as views of the buffers (the arm model's terms: once the first frame is in)
        controller._dq = state_out["filtered_dq"]
        controller._twist = command_in["twist"]
        controller.integral = command_in["integral"]
        controller._motion_torque = state_in["motion_torque"]
        self._model = controller.model
        self._q, self._filtered_dq = self.state_in[STATE_IN["readings.q"]], state_out["filtered_dq"]
        self._terms = state_out["terms"]
        self._linked = False  # the model's q, dq and terms: views of what the C writes, from the first frame on

    def _bounds(self, bounds: BodyBounds) -> _Bounds:
        """A kind's bounds as the C reads them (the arrays kept alive with this object)."""
        center, half = bounds.center, bounds.half
        self._kept = [*getattr(self, "_kept", []), center, half]  # the C holds their addresses
        if len(bounds.quaternions) > 1:
            raise ValueError("the C path checks one quaternion a body")
        return _Bounds(address(center), address(half), bounds.quaternions[0] if bounds.quaternions else -1)

    @classmethod
    def build(cls, controller, arm: int, bounds: WireBounds) -> NativeFrames | None:
        """The C path for `controller` (arm index `arm`, messages checked against `bounds`), or None where it
        cannot be built."""
        if (sys.byteorder != "little" or not native_enabled() or controller.state_function is None
                or controller.command_function is None):
            return None
        library = shared_library(f"robot_frames_{controller.model.spec.name}",
                                 _source(controller.state_function, controller.command_function))
        if library is None:
            return None
        try:
            return cls(library, controller, arm, bounds)
        except OSError:  # built but not loadable here (a cache on a noexec mount, say)
            return None

    def frame(self, payload: bytes, first: int, last: int) -> int:
        """A sensor frame checked, its sequence number within [first, last], and taken (code 0 or OUT_NONFINITE)."""
        struct = self._struct
        struct.first, struct.last = first, last
        code = self._frame(self._pointer, payload, len(payload))
        if code == 0 or code == OUT_NONFINITE:  # the frame taken: the model's terms are new
            if self._linked:
                self._model.terms_written()
            else:
                self._model.take_terms(self._q, self._filtered_dq, self._terms)
                self._linked = True
        return code

    def setpoint(self, payload: bytes, first: int, last: int) -> int:
        """A setpoint message checked, its sequence number within [first, last] (code 0: in `sequence`)."""
        struct = self._struct
        struct.first, struct.last = first, last
        return self._setpoint(self._pointer, payload, len(payload))

    def command(self, setpoint_message: bytes) -> int:
        return self._command(self._pointer, setpoint_message)

    @property
    def tick(self) -> int:
        """The sequence number of the last frame taken."""
        return self._struct.tick

    @property
    def time(self) -> float:
        """Its simulated time [s]."""
        return self._struct.time

    @property
    def sequence(self) -> int:
        """The sequence number of the last setpoint checked."""
        return self._struct.sequence

    @property
    def state_message(self) -> bytes:
        return self._state_msg.tobytes()

    @property
    def torque_message(self) -> bytes:
        return self._torque_msg.tobytes()
