"""The wire contract between the service and its clients: key expressions and message layouts.

Every message is little-endian: a 24-byte header, then the kind's fixed body.

    header = magic b"TNDM" (4 bytes), version u16, kind u16, sequence u64, sim_time f64 [s]

Bodies are arrays of float64 after a u32 arm index and 4 bytes of padding
(status has its own layout). Poses travel as position [m] then a unit
quaternion [w, x, y, z]. docs/protocol.md is the reference for writing a
client in another language; this module is the one implementation.

A Decoder refuses a message of the wrong size, magic, version or kind, or
holding a non-finite number, and counts what it refused by reason; nothing
refused is returned.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from enum import IntEnum

import numpy as np

from models.errors import TandemError
from service.codegen.layout import Layout
from service.cooperation.states import Phase, TaskState
from solvers.priority import Priority

MAGIC = b"TNDM"
VERSION = 2
HEADER = struct.Struct("<4sHHQd")


class Kind(IntEnum):
    SENSOR_FRAME = 1
    TORQUE_COMMAND = 2
    ARM_STATE = 3
    ARM_SETPOINT = 4
    OBJECT_STATE = 5
    STATUS = 6


FIELDS: dict[Kind, tuple[tuple[str, int], ...]] = {
    # name, number of float64
    Kind.SENSOR_FRAME: (("q", 6), ("dq", 6), ("wrench_sensor", 6), ("contact_force", 1)),
    Kind.TORQUE_COMMAND: (("torques", 6),),
    Kind.ARM_STATE: (("pose", 7), ("twist", 6), ("wrench", 6), ("torque_map", 36), ("torque_low", 6),
                     ("torque_high", 6)),
    Kind.ARM_SETPOINT: (("pose", 7), ("twist", 6), ("acceleration", 6), ("wrench", 6)),
    Kind.OBJECT_STATE: (("pose", 7), ("twist", 6), ("wrench", 6), ("env_estimate", 6)),
}
"""Each arm-indexed kind's body after the arm index: float64 fields in this order."""
LAYOUTS: dict[Kind, Layout] = {kind: Layout(fields, f"{kind.name} body") for kind, fields in FIELDS.items()}
"""The same bodies as Layouts (service/codegen/layout.py): where each field lies among the body's floats."""

ARM_PREFIX = struct.Struct("<I4x")
STATUS_BODY = struct.Struct("<IIIIQQQddd")
"""phase code, priority code, task state code, 4 bytes of padding (0), QP solves, failures, fallbacks,
position error [m], orientation error [rad], internal force error [N]. A code is the member's index in its
enum's order (Phase, Priority, TaskState)."""

_PHASES, _PRIORITIES, _STATES = tuple(Phase), tuple(Priority), tuple(TaskState)
"""The members by code."""
_PHASE_CODE = {p: code for code, p in enumerate(_PHASES)}
_PRIORITY_CODE = {p: code for code, p in enumerate(_PRIORITIES)}
_STATE_CODE = {s: code for code, s in enumerate(_STATES)}
"""The codes by member (its value as a plain str finds it too)."""


def body_size(kind: Kind) -> int:
    """Bytes after the header for `kind`."""
    if kind == Kind.STATUS:
        return STATUS_BODY.size
    return ARM_PREFIX.size + 8 * LAYOUTS[kind].size


def message_size(kind: Kind) -> int:
    return _SIZE[kind]


def message_floats(kind: Kind) -> int:
    """Floats in the body of an arm kind (what encode_body takes)."""
    return _FLOATS[kind]


def field_slice(kind: Kind, name: str) -> slice:
    """Where field `name` lies in the body of an arm kind (its floats, FIELDS order)."""
    layout = LAYOUTS[kind]
    if name not in layout.sizes:
        raise ValueError(f"{Kind(kind).name} has no field {name!r}")
    return layout.slice(name)


_SIZE = {kind: HEADER.size + body_size(kind) for kind in Kind}
_KINDS = {kind.value: kind for kind in Kind}
_LAYOUT: dict[Kind, tuple[tuple[str, int, int], ...]] = {
    kind: tuple((name, layout.offset(name), n) for name, n in layout) for kind, layout in LAYOUTS.items()}
"""Per arm kind: (field, first float, number of floats) in body order."""
_BODY_AT = HEADER.size + ARM_PREFIX.size
_FLOATS = {kind: layout.size for kind, layout in LAYOUTS.items()}
_F8 = np.dtype("<f8")  # made once: a dtype given as a string is parsed at every call
_SIZE_BY_CODE = {int(kind): size for kind, size in _SIZE.items()}
_FLOATS_BY_CODE = {int(kind): n for kind, n in _FLOATS.items()}
_STATUS = int(Kind.STATUS)
_ARM_HEADER = struct.Struct(HEADER.format + ARM_PREFIX.format[1:])
"""The header and the arm prefix, packed in one call."""


def key(cell: str, kind: Kind, arm: str | None = None) -> str:
    """The key expression a message of `kind` is published on (under tandem/<cell>/)."""
    paths = {
        Kind.SENSOR_FRAME: f"plant/sensors/{arm}",
        Kind.TORQUE_COMMAND: f"robot/{arm}/torques",
        Kind.ARM_STATE: f"robot/{arm}/state",
        Kind.ARM_SETPOINT: f"service/setpoint/{arm}",
        Kind.OBJECT_STATE: "service/object",
        Kind.STATUS: "service/status",
    }
    if kind in (Kind.SENSOR_FRAME, Kind.TORQUE_COMMAND, Kind.ARM_STATE, Kind.ARM_SETPOINT) and not arm:
        raise ValueError(f"{kind.name} is published per arm: give the arm's name")
    return f"tandem/{cell}/{paths[kind]}"


QUERIES = ("status", "config", "command", "who")


def query_key(cell: str, role: str, name: str) -> str:
    """Key of a queryable: role plant, service, robot/<arm> or router; name status (all but a router), config and
    command (service), who (all)."""
    if name not in QUERIES:
        raise ValueError(f"query must be one of {', '.join(QUERIES)}, got {name!r}")
    return f"tandem/{cell}/{role}/query/{name}"


class ProtocolError(TandemError):
    """A message that cannot be encoded (bad shape or a non-finite value)."""


class Message:
    """A decoded message: header fields, the arm index (arm kinds), the body's named values and, for the arm
    kinds, the body's floats whole (`values`, views of it, are made when first asked for)."""

    __slots__ = ("kind", "sequence", "sim_time", "arm", "body", "_values")

    def __init__(self, kind: Kind, sequence: int, sim_time: float, arm: int, values: dict | None = None,
                 body: np.ndarray | None = None):
        self.kind, self.sequence, self.sim_time, self.arm = kind, sequence, sim_time, arm
        self.body, self._values = body, values

    @property
    def values(self) -> dict:
        """Field name -> value: a view of the body for an array field, a float for a one-number field."""
        if self._values is None:
            body = self.body
            self._values = {name: (body[at : at + n] if n > 1 else float(body[at])) for name, at, n in
                            _LAYOUT[self.kind]}
        return self._values


def _code(codes: dict, field: str, value) -> int:
    """A status field's code (ProtocolError naming the values allowed)."""
    code = codes.get(value)
    if code is None:
        raise ProtocolError(f"status: {field} must be one of {', '.join(codes)}, got {value!r}")
    return code


def encode(kind: Kind, sequence: int, sim_time: float, arm: int = 0, **values) -> bytes:
    """Bytes of one message; every field of the kind must be given, with its length, all finite."""
    kind = _KINDS[int(kind)]
    if kind == Kind.STATUS:
        header = HEADER.pack(MAGIC, VERSION, kind, sequence, sim_time)
        fields = [_code(_PHASE_CODE, "phase", values["phase"]), _code(_PRIORITY_CODE, "priority", values["priority"]),
                  _code(_STATE_CODE, "state", values["state"]), 0, values["solves"], values["failures"],
                  values["fallbacks"], values["position_error"], values["orientation_error"],
                  values["internal_force_error"]]
        if not all(np.isfinite(fields[7:])) or not np.isfinite(sim_time):
            raise ProtocolError("status: every number must be finite")
        return header + STATUS_BODY.pack(*fields)
    parts = []
    for name, _, n in _LAYOUT[kind]:
        if name not in values:
            raise ProtocolError(f"{kind.name}: missing field {name!r}")
        v = np.asarray(values[name], dtype="<f8").ravel()
        if v.size != n:
            raise ProtocolError(f"{kind.name}.{name} must have {n} numbers, got {v.size}")
        parts.append(v)
    return encode_body(kind, sequence, sim_time, arm, np.concatenate(parts) if len(parts) > 1 else parts[0])


def encode_body(kind: Kind, sequence: int, sim_time: float, arm: int, body: np.ndarray) -> bytes:
    """Bytes of one message of an arm kind from its body's floats whole, in FIELDS order (as Message.body)."""
    code = int(kind)
    n = _FLOATS_BY_CODE.get(code)
    if n is None:
        what = _KINDS[code].name.lower() if code in _KINDS else f"kind {code}"
        raise ProtocolError(f"{what} has no float body: encode it with encode()")
    if type(body) is not np.ndarray or body.dtype != _F8:
        body = np.asarray(body, dtype=_F8)
    if body.shape != (n,):
        raise ProtocolError(f"{_KINDS[code].name}: the body must be {n} numbers, got shape {body.shape}")
    raw = body.tobytes()
    if not (_finite_bytes(raw, 0) and math.isfinite(sim_time)):
        raise ProtocolError(f"{_KINDS[code].name}: every number must be finite")
    return _ARM_HEADER.pack(MAGIC, VERSION, code, sequence, sim_time, arm) + raw


def _finite_bytes(raw: bytes, start: int) -> bool:
    """True when no float64 of raw[start:] is NaN or infinite, with a byte search first. A non-finite float64
    has every exponent bit set, so its last byte (little-endian) is 0x7F or 0xFF; only when some number's is
    (a finite one's too from 2**1009 up) are the numbers checked as numbers."""
    last = raw[start + 7 :: 8]
    if 0x7F not in last and 0xFF not in last:
        return True
    return _all_finite(np.frombuffer(raw, _F8, -1, start))


def _all_finite(values: np.ndarray) -> bool:
    """True when no value is NaN or infinite: no zero byte among isfinite's (a byte search, cheaper than
    count_nonzero or .all(); an int needle, cheaper than a bytes one)."""
    return 0 not in np.isfinite(values).tobytes()


def arm_body(data: bytes) -> np.ndarray:
    """The floats of an arm kind's message after its header and arm index (a view; unchecked: for a message
    this process made or a Decoder took)."""
    return np.frombuffer(data, _F8, -1, _BODY_AT)


def refusals(decoders) -> dict[str, int]:
    """The refusals of several decoders (one per stream of a receiver), summed by reason."""
    total: Counter = Counter()
    for decoder in decoders:
        total.update(decoder.refused)
    return dict(total)


class Decoder:
    """Decodes the kinds it expects; refuses anything else and counts why (`refused`)."""

    def __init__(self, *kinds: Kind, arm: int | None = None, bounds=None):
        """kinds: the kinds expected (all when none is given); arm: the arm index an arm kind must carry (the
        arm of the key it comes on), refused as "arm" otherwise (None: any); bounds: a WireBounds
        (service/wire/bounds.py) whose admits(kind, arm, body) an arm kind's body must pass, and whose
        max_time its time must not pass, refused as "range" otherwise (None: no bounds)."""
        self.kinds = {Kind(k) for k in kinds} if kinds else set(Kind)
        self._expected = {k.value: k for k in self.kinds}
        self.arm, self.bounds = arm, bounds
        self.refused: Counter = Counter()
        self.accepted = 0

    def refuse(self, reason: str) -> None:
        """Count a refusal of a message not decoded (the decoder's own, or a receiver's that checks first)."""
        self.refused[reason] += 1
        return None

    def overrule(self, reason: str) -> None:
        """A message decoded here that its receiver refuses (a sequence number its stream cannot carry): counted
        as refused for `reason`, no longer as accepted."""
        self.accepted -= 1
        self.refused[reason] += 1

    def decode(self, data: bytes) -> Message | None:
        """The message, or None (counted in `refused` by reason: size, magic, version, kind, nonfinite,
        arm, range)."""
        if type(data) is not bytes:  # the body is a view of data: it must not change after
            data = bytes(data)
        size = len(data)
        if size >= _ARM_HEADER.size:  # the arm prefix read with the header (one call; status ignores it)
            magic, version, code, sequence, sim_time, arm = _ARM_HEADER.unpack_from(data)
        elif size >= HEADER.size:
            magic, version, code, sequence, sim_time = HEADER.unpack_from(data)
        else:
            return self.refuse("size")
        if magic != MAGIC:
            return self.refuse("magic")
        if version != VERSION:
            return self.refuse("version")
        kind = self._expected.get(code)
        if kind is None:
            return self.refuse("kind")
        if size != _SIZE_BY_CODE[code]:  # int keys: an IntEnum's hash is a Python call
            return self.refuse("size")
        if not math.isfinite(sim_time):
            return self.refuse("nonfinite")
        if code == _STATUS:
            status = STATUS_BODY.unpack_from(data, HEADER.size)
            phase, priority, state, padding, solves, failures, fallbacks, pos, rot, internal = status
            if phase >= len(_PHASES) or priority >= len(_PRIORITIES) or state >= len(_STATES) or padding:
                return self.refuse("kind")
            if not (math.isfinite(pos) and math.isfinite(rot) and math.isfinite(internal)):
                return self.refuse("nonfinite")
            values = {"phase": _PHASES[phase], "priority": _PRIORITIES[priority], "state": _STATES[state],
                      "solves": solves,
                      "failures": failures, "fallbacks": fallbacks, "position_error": pos, "orientation_error": rot,
                      "internal_force_error": internal}
            self.accepted += 1
            return Message(kind, sequence, sim_time, 0, values)
        if not _finite_bytes(data, _BODY_AT):
            return self.refuse("nonfinite")
        # a view of the message's bytes (immutable, so the body is read-only): positional arguments, since
        # frombuffer's keywords add to the cost of every message
        if self.arm is not None and arm != self.arm:
            return self.refuse("arm")
        body = np.frombuffer(data, _F8, _FLOATS_BY_CODE[code], _BODY_AT)
        if self.bounds is not None and not (0.0 <= sim_time <= self.bounds.max_time
                                            and self.bounds.admits(kind, arm, body)):
            return self.refuse("range")
        self.accepted += 1
        return Message(kind, sequence, sim_time, arm, None, body)
