"""The task's phases and its states: where it is on its timeline, and what an operator can do with it.

Phase's order is the status message's phase code (docs/protocol.md): keep it.
"""

from __future__ import annotations

from enum import StrEnum


class Phase(StrEnum):
    """The supervisor's phases: hold -> squeeze -> move -> settle -> final_hold -> done, or, after a safe stop,
    stopped (the final hold where the box was) -> done."""

    HOLD = "hold"
    SQUEEZE = "squeeze"
    MOVE = "move"
    SETTLE = "settle"
    FINAL_HOLD = "final_hold"
    DONE = "done"
    STOPPED = "stopped"


class TaskState(StrEnum):
    """The task as an operator sees it: idle (before the arms are seen), waiting (for start), running, paused,
    stopped (safe stop, holding), done."""

    IDLE = "idle"
    WAITING = "waiting"
    RUNNING = "running"
    PAUSED = "paused"
    STOPPED = "stopped"
    DONE = "done"
