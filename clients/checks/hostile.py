"""A generated set of hostile messages for a running cell: every one must be refused by its receiver.

For each key a receiver of the cell subscribes to (sensor frames, torques, states, setpoints, status) the set
holds messages truncated, extended, of a wrong magic, version or kind, with a NaN, infinite, huge or out of
range number, a quaternion that is not a unit one, another arm's index, sequence numbers 0, old, far ahead
and 2**64 - 1, and replays of real messages captured earlier. None of them is a message the cell could have
sent: a test sends them into a running cell and asks that none is applied and every one is counted.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from models.cell import Cell
from service.wire.bounds import WireBounds
from service.wire.protocol import HEADER, LAYOUTS, MAGIC, STATUS_BODY, VERSION, Kind, encode_body, key, message_size

OLD_BY = 100
"""[ticks] an old sequence number is at least this far behind the newest tick seen (replays too)."""
FAR_AHEAD = 100_000
"""[ticks] a far-ahead sequence number is at least this far past the newest tick seen."""
STATUS_FAR_AHEAD = 1 << 32
"""A far-ahead status sequence number is at least this far past the newest status seen (the status counter's
window is wide: clients/runs/distributed.STATUS_AHEAD)."""

ARM_CATEGORIES = ("truncated", "extended", "magic", "version", "kind", "nonfinite", "huge", "out_of_range",
                  "quaternion", "other_arm", "sequence_zero", "sequence_old", "sequence_ahead", "sequence_max",
                  "replay")
"""What is wrong with a hostile message of an arm kind (quaternion: kinds with a pose only)."""
STATUS_CATEGORIES = ("truncated", "extended", "magic", "version", "kind", "nonfinite", "status_code",
                     "sequence_zero", "sequence_ahead", "sequence_max")
"""What is wrong with a hostile status message (its sequence numbers: the service's status counter)."""


@dataclass(frozen=True)
class Stream:
    """One key a receiver subscribes to: its kind and arm index (None: the status)."""

    key: str
    kind: Kind
    arm: int | None


class HostileSet:
    """Hostile messages for the cell `cell` named `name`, drawn from a seeded generator (`seed`)."""

    def __init__(self, cell: Cell, name: str = "cell", seed: int = 0):
        self.cell, self.bounds = cell, WireBounds.for_cell(cell)
        self.rng = np.random.default_rng(seed)
        arms = [s.name for s in cell.specs]
        self.streams = tuple(Stream(key(name, kind, arm), kind, k) for k, arm in enumerate(arms)
                             for kind in (Kind.SENSOR_FRAME, Kind.TORQUE_COMMAND, Kind.ARM_STATE, Kind.ARM_SETPOINT)
                             ) + (Stream(key(name, Kind.STATUS), Kind.STATUS, None),)

    def messages(self, count: int, tick: int, status_sequence: int = 0,
                 captured: dict[str, list[bytes]] | None = None) -> Iterator[tuple[Stream, bytes, str]]:
        """`count` hostile messages (stream, bytes, category) for a cell whose newest tick seen is `tick` (at
        least OLD_BY) and whose newest status sequence seen is `status_sequence`; captured: real messages by
        key, replayed when old enough."""
        if tick < OLD_BY:
            raise ValueError(f"tick must be at least {OLD_BY} (old sequence numbers must exist), got {tick}")
        for _ in range(count):
            stream = self.streams[self.rng.integers(len(self.streams))]
            if stream.kind == Kind.STATUS:
                category = STATUS_CATEGORIES[self.rng.integers(len(STATUS_CATEGORIES))]
                yield stream, self._status(category, status_sequence), category
                continue
            category = ARM_CATEGORIES[self.rng.integers(len(ARM_CATEGORIES))]
            if category == "quaternion" and "pose" not in LAYOUTS[stream.kind].sizes:
                category = "huge"
            if category == "replay":
                old = [m for m in (captured or {}).get(stream.key, ())
                       if struct.unpack_from("<Q", m, 8)[0] <= tick - OLD_BY]
                if not old:
                    category = "sequence_old"
                else:
                    yield stream, old[self.rng.integers(len(old))], category
                    continue
            yield stream, self._arm(stream, category, tick), category

    def _valid_body(self, stream: Stream) -> np.ndarray:
        """A body within its bounds (a point drawn inside them), its quaternions unit ones."""
        bounds = self.bounds.of(stream.kind, stream.arm)
        body = bounds.center + self.rng.uniform(-0.5, 0.5, bounds.center.size) * bounds.half
        for at in bounds.quaternions:
            q = self.rng.normal(size=4)
            body[at : at + 4] = q / np.linalg.norm(q)
        return body

    def _arm(self, stream: Stream, category: str, tick: int) -> bytes:
        rng = self.rng
        body = self._valid_body(stream)
        bounds = self.bounds.of(stream.kind, stream.arm)
        sequence = int(tick - OLD_BY - rng.integers(0, tick - OLD_BY + 1))  # old unless the category says
        time, arm = sequence * 1e-3, stream.arm
        at = int(rng.integers(body.size))
        if category == "huge":
            body[at] = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(5, 308)
        elif category == "out_of_range":
            body[at] = bounds.center[at] + rng.choice([-1.0, 1.0]) * bounds.half[at] * rng.uniform(1.01, 10.0)
        elif category == "quaternion":
            q_at = bounds.quaternions[0]
            body[q_at : q_at + 4] *= rng.choice([0.0, 0.5, 1.01, 2.0])
        elif category == "other_arm":
            arm = int(rng.choice([a for a in range(len(self.cell.specs)) if a != stream.arm] + [2, 2**32 - 1]))
        elif category == "sequence_zero":
            sequence = 0
        elif category == "sequence_ahead":
            sequence = int(tick + FAR_AHEAD + rng.integers(0, 2**62))
        elif category == "sequence_max":
            sequence = 2**64 - 1
        if category not in ("sequence_old", "sequence_ahead", "sequence_max", "sequence_zero"):
            # a sequence number the stream could carry next: only the category's own fault refuses it
            sequence = int(tick + rng.integers(0, 3))
        time = min(sequence * 1e-3, 1e6)
        message = bytearray(encode_body(stream.kind, sequence, time, arm, body))
        return bytes(self._framing(message, category, stream.kind))

    def _status(self, category: str, status_sequence: int) -> bytes:
        rng = self.rng
        sequence = status_sequence + int(rng.integers(1, 3))
        if category == "sequence_zero":
            sequence = 0
        elif category == "sequence_ahead":
            sequence = status_sequence + STATUS_FAR_AHEAD + int(rng.integers(0, 2**62))
        elif category == "sequence_max":
            sequence = 2**64 - 1
        phase = int(rng.integers(7, 2**32)) if category == "status_code" else 5  # 5: done
        message = bytearray(HEADER.pack(MAGIC, VERSION, Kind.STATUS, sequence, 1.0)
                            + STATUS_BODY.pack(phase, 0, 5, 0, 1, 0, 0, 0.0, 0.0, 0.0))  # state 5: done
        return bytes(self._framing(message, category, Kind.STATUS))

    def _framing(self, message: bytearray, category: str, kind: Kind) -> bytearray:
        """The faults of the message's frame: its length, magic, version, kind, a non-finite number."""
        rng = self.rng
        if category == "truncated":
            return message[: int(rng.integers(0, len(message)))]
        if category == "extended":
            return message + bytes(rng.integers(0, 256, int(rng.integers(1, 65)), dtype=np.uint8))
        if category == "magic":
            message[:4] = b"TNDX"
        elif category == "version":
            struct.pack_into("<H", message, 4, VERSION + int(rng.integers(1, 65535 - VERSION)))
        elif category == "kind":
            others = [int(k) for k in Kind if k != kind and message_size(k) != len(message)]
            struct.pack_into("<H", message, 6, int(rng.choice(others + [0, 7, 65535])))
        elif category == "nonfinite":
            floats = (len(message) - HEADER.size) // 8 - 1  # after the arm index and its padding
            at = 16 if rng.random() < 0.2 else HEADER.size + 8 + 8 * int(rng.integers(0, floats))
            if kind == Kind.STATUS:
                at = 16 if rng.random() < 0.5 else HEADER.size + STATUS_BODY.size - 8 * int(rng.integers(1, 4))
            struct.pack_into("<d", message, at, float(rng.choice([np.nan, np.inf, -np.inf])))
        return message
