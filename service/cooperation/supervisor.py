"""The supervisor: runs a task through its phases and stops it safely when an error passes its limit.

Phases: hold -> squeeze (internal force and environment command ramp up) ->
move (the path) -> settle -> final_hold -> done. A safe stop holds the box
where it is (the reference freezes at the measured pose, the internal force is
kept) and records why; the task then ends after the final hold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from service.cooperation.states import Phase
from service.cooperation.task import TaskConfig

PAUSE_TIME = 0.5
"""[s] over which a pause slows the task to a stop, and a resume brings it back to full speed."""


def smooth_ramp(x: float) -> float:
    """0 -> 1 with zero slope at both ends (min-jerk), x clipped to [0, 1]."""
    x = min(max(x, 0.0), 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x**2)


def smooth_ramp_slope(x: float) -> float:
    """d smooth_ramp / dx."""
    if x <= 0.0 or x >= 1.0:
        return 0.0
    return 30.0 * x**2 * (1.0 - x) ** 2


class TaskClock:
    """The task's time [s]: it runs at `rate` of real time, 1 when running and 0 when paused or waiting.

    A pause or a resume moves the rate between 0 and 1 along a min-jerk ramp
    over PAUSE_TIME, so the reference slows down along its path and stops
    without a jump in velocity or acceleration.
    """

    def __init__(self, running: bool = True):
        self.time = 0.0
        self._from = self._to = 1.0 if running else 0.0
        self.real_time = 0.0  # [s] real (simulated) time since the start, whatever the rate
        self._since = 0.0  # [s] real time of the last change

    @property
    def running(self) -> bool:
        """True once asked to run (the rate may still be ramping up)."""
        return self._to == 1.0

    def rate(self) -> tuple[float, float]:
        """The rate [1] and its derivative [1/s] now."""
        x = (self.real_time - self._since) / PAUSE_TIME
        if x >= 1.0:
            return self._to, 0.0
        span = self._to - self._from
        return self._from + span * smooth_ramp(x), span * smooth_ramp_slope(x) / PAUSE_TIME

    def set_running(self, running: bool) -> None:
        self._from, _ = self.rate()
        self._to = 1.0 if running else 0.0
        self._since = self.real_time

    def advance(self, period: float) -> None:
        """One control period [s] of real time has passed."""
        rate, _ = self.rate()
        self.time += rate * period
        self.real_time += period


INTERNAL_WATCHED = (Phase.MOVE, Phase.SETTLE, Phase.FINAL_HOLD)
"""The phases in which the internal force error is held to its limit (it is built up before)."""


@dataclass
class Supervisor:
    """Phase clock and safety watch for one task."""

    task: TaskConfig
    path_duration: float
    stop_reason: str | None = None
    stopped_at: float | None = None
    boundaries: dict[Phase, tuple[float, float]] = field(default_factory=dict)  # [s] each timed phase's span
    _phase_at: float = field(default=math.nan, repr=False)  # the instant of the last phase() answer
    _phase: Phase | None = field(default=None, repr=False)  # and that answer

    def __post_init__(self):
        p = self.task.phases
        t = 0.0
        for name, length in ((Phase.HOLD, p.hold), (Phase.SQUEEZE, p.squeeze), (Phase.MOVE, self.path_duration),
                             (Phase.SETTLE, p.settle), (Phase.FINAL_HOLD, p.final_hold)):
            self.boundaries[name] = (t, t + length)
            t += length
        self.total = t

    def phase(self, t: float) -> Phase:
        if t == self._phase_at:  # the cycle, its watch and the loop's `done` all ask at the cycle's instant
            return self._phase
        if self.stop_reason is not None:
            phase = Phase.STOPPED if t < self.stopped_at + self.task.phases.final_hold else Phase.DONE
        else:
            phase = next((name for name, (a, b) in self.boundaries.items() if a <= t < b), Phase.DONE)
        self._phase_at, self._phase = t, phase
        return phase

    def path_time(self, t: float) -> float:
        """Time along the path [s] (0 before the move, its end after)."""
        a, b = self.boundaries[Phase.MOVE]
        return min(max(t - a, 0.0), b - a)

    def ramp(self, t: float) -> float:
        """0 -> 1 over the squeeze phase: scales the internal force and the environment command.

        After a safe stop it stays at its value at the stop: the internal force is kept, not finished.
        """
        if self.stopped_at is not None:
            t = min(t, self.stopped_at)
        a, b = self.boundaries[Phase.SQUEEZE]
        return smooth_ramp((t - a) / (b - a))

    def stop(self, t: float, reason: str) -> None:
        """Stop safely now (an operator's stop, a lost arm); the first reason is kept."""
        if self.stop_reason is None:
            self.stop_reason = f"{reason} at t = {t:.3f} s"
            self.stopped_at = t
            self._phase_at = math.nan

    def watch(self, t: float, position_error: float, orientation_error: float, internal_error: float) -> None:
        """Stop safely the first time an error passes its limit (measured values)."""
        if self.stop_reason is not None:
            return
        lim = self.task.limits
        if (position_error <= lim.position_error and orientation_error <= lim.orientation_error
                and (internal_error <= lim.internal_force_error or self.phase(t) not in INTERNAL_WATCHED)):
            return  # the usual cycle (a NaN fails every comparison and goes on to the checks)
        checks = [
            (position_error, lim.position_error, "object position error", "m"),
            (orientation_error, lim.orientation_error, "object orientation error", "rad"),
        ]
        if self.phase(t) in INTERNAL_WATCHED:
            checks.append((internal_error, lim.internal_force_error, "internal force error", "N"))
        for value, limit, what, unit in checks:
            if not math.isfinite(value) or value > limit:
                self.stop(t, f"{what} {value:.4g} {unit} passed its limit {limit:g} {unit}")
                return
