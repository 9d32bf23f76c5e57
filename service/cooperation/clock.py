"""How the cell's processes keep time (docs/protocol.md, One cycle): every process of a cell runs on one Clock.

Below the wire protocol, in the cooperation layer: the task a cell runs depends on it (task.task_for_clock).
"""

from __future__ import annotations

from enum import StrEnum


class Clock(StrEnum):
    """lockstep: the plant is the clock, and tick k's torques apply the setpoints of tick k (four hops a tick);
    pipelined: the plant is the clock, and tick k's torques apply the setpoints of tick k - 1 (tick 0's its
    own), so the service's cycle runs while the plant steps, as in real time, but deterministically;
    realtime: the plant steps on the wall clock every period; each frame is answered with the newest setpoint.
    """

    LOCKSTEP = "lockstep"
    PIPELINED = "pipelined"
    REALTIME = "realtime"


SETPOINT_LAG = {Clock.LOCKSTEP: 0, Clock.PIPELINED: 1}
"""[ticks] between the setpoint and the torques that apply it, on the clocks where it is fixed."""
