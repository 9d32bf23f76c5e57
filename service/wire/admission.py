"""Which sequence numbers a receiver takes on one stream: newer than the newest it took, and plausible.

Every stream is anchored to what its receiver knows for itself. Where the receiver has a tick of its own (the
plant: torques answer the frame it published; a robot: setpoints answer the state it sent), a message may be
at most that tick and at least `behind` ticks older. Where it has none (a robot's frames, the service's
states), a message may be at most `ahead` ticks past the newest it took (the first one: past tick 0), and in
real time the window moves on with the wall clock, so a stall that ends is caught up with. One message can
never move the window further than that: a forged 2**64 - 1 is refused, not adopted.
"""

from __future__ import annotations

import time
from collections.abc import Callable

OLD = "old"
"""Refusal: not newer than the newest taken (a replay, a duplicate), or older than the receiver allows."""
AHEAD = "ahead"
"""Refusal: further ahead than the stream can be."""

AHEAD_TICKS = 64
"""[ticks] how far past the newest taken a stream without its receiver's own tick may jump (a lost message, a
late one; in real time also the wall clock's ticks since)."""
BEHIND_TICKS = 20
"""[ticks] how much older than the receiver's own tick an answer may be (a real-time answer that came late)."""


class SequenceWindow:
    """The sequence numbers one stream's next message may carry, and the newest taken.

    ahead: AHEAD_TICKS by default; period [s]: on a wall clock, the stream's period (the window grows by the
    ticks elapsed since the newest was taken); None where the stream only moves when its sender's clock does.
    """

    __slots__ = ("ahead", "period", "newest", "_taken_at", "_clock")

    def __init__(self, ahead: int = AHEAD_TICKS, period: float | None = None,
                 clock: Callable[[], float] = time.monotonic):
        if ahead < 1:
            raise ValueError(f"ahead must be at least 1 tick, got {ahead}")
        if period is not None and not period > 0.0:
            raise ValueError(f"period must be positive [s], got {period}")
        self.ahead, self.period, self._clock = ahead, period, clock
        self.newest = -1
        """The newest sequence number taken; -1 before the first."""
        self._taken_at = 0.0

    def span(self, own_tick: int | None = None, behind: int = BEHIND_TICKS) -> tuple[int, int]:
        """[first, last]: the sequence numbers the next message may carry. own_tick: the receiver's own tick,
        which the stream answers (then at most it, at least `behind` older); None: anchored to the newest."""
        first = self.newest + 1
        if own_tick is not None:
            return max(first, own_tick - behind), own_tick
        last = max(self.newest, 0) + self.ahead
        if self.period is not None and self.newest >= 0:
            last += int((self._clock() - self._taken_at) / self.period)
        return first, last

    def refusal(self, sequence: int, own_tick: int | None = None, behind: int = BEHIND_TICKS) -> str | None:
        """Why `sequence` is refused (OLD, AHEAD), or None when it may be taken."""
        first, last = self.span(own_tick, behind)
        if sequence < first:
            return OLD
        if sequence > last:
            return AHEAD
        return None

    def take(self, sequence: int) -> None:
        """`sequence` is the newest taken (refusal() said None for it)."""
        self.newest = sequence
        if self.period is not None:
            self._taken_at = self._clock()


class Stream:
    """One stream as its receiver takes it: decoded by `decoder` (a protocol.Decoder: its checks, its counts),
    then its sequence number within `window`; a message refused by either is counted in `decoder.refused`."""

    __slots__ = ("decoder", "window")

    def __init__(self, decoder, window: SequenceWindow | None = None):
        self.decoder = decoder
        self.window = window if window is not None else SequenceWindow()

    def read(self, payload: bytes, own_tick: int | None = None, behind: int = BEHIND_TICKS, past: int = -1):
        """The message, taken, or None when refused. own_tick, behind: as SequenceWindow.span; past: a sequence
        number the receiver has gone past already (refused as OLD up to it)."""
        msg = self.decoder.decode(payload)
        if msg is None:
            return None
        reason = self.window.refusal(msg.sequence, own_tick, behind)
        if reason is None and msg.sequence <= past:
            reason = OLD
        if reason is not None:
            self.decoder.overrule(reason)
            return None
        self.window.take(msg.sequence)
        return msg
