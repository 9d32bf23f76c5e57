"""The in-process runner: plant, robot controllers and coordination service wired by direct calls.

One cycle: the plant's sensor frame -> each robot controller's arm state ->
the service's setpoints -> each robot controller's torques -> the plant steps
one period. The runner records the time series (true values from the
simulation beside what the controllers measured) for the report.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from clients.builders import build_robot, build_service
from clients.plant.plant import Plant, PlantConfig
from clients.runs.result import RunResult, derive_truth
from service.cooperation.task import TaskConfig
from service.recording.run_log import RunLog


class InProcessCell:
    """The whole system in one process: build it, then `run()`."""

    def __init__(self, task: TaskConfig, plant_config: PlantConfig, setpoint_delay: int = 0, skip_every: int = 0):
        """What pipelined and real time over Zenoh do, to study it in process: setpoint_delay, the service's
        cycles between a setpoint and the torques that apply it (each robot answers a frame at once with the
        newest setpoint; ticks when the service skips none); skip_every, the service misses one tick in every
        skip_every (0: none; the robots apply the last setpoint again, and the service's next cycle integrates
        over both ticks)."""
        if not 0 <= setpoint_delay <= 100:
            raise ValueError(f"setpoint_delay must be 0-100 ticks, got {setpoint_delay}")
        if skip_every != 0 and not 2 <= skip_every <= 1000:
            raise ValueError(f"skip_every must be 0 (no skips) or 2-1000 ticks, got {skip_every}")
        self.setpoint_delay, self.skip_every = setpoint_delay, skip_every
        self.task = task
        self.plant = Plant(plant_config)
        cell = self.plant.cell
        period = plant_config.control_period
        self.robots = [build_robot(task, cell, k, period) for k in range(len(cell.specs))]
        self.service = build_service(task, cell, period)
        self.period = period

    def run(self, progress: Callable[[float, float, str], None] | None = None, max_seconds: float = 600.0) -> RunResult:
        """Run the task to its end (or max_seconds of simulated time); progress(t, total, phase) now and then."""
        plant, robots, service = self.plant, self.robots, self.service
        frame = plant.reset()
        for r in robots:
            r.reset()
        states = [r.state(frame) for r in robots]
        service.start(states)
        log = RunLog()
        total = service.supervisor.total
        cycles = 0
        pending: list = []  # the setpoints of the last setpoint_delay + 1 cycles, oldest first
        ticks, since = 0, 1  # plant ticks, and ticks since the service's last cycle
        while not service.done and frame.time < max_seconds:
            skipped = self.skip_every and ticks % self.skip_every == self.skip_every - 1
            if not skipped:
                setpoints, rec = service.cycle(states, since)
                pending.append(setpoints)
                applied = pending.pop(0) if len(pending) > self.setpoint_delay else pending[0]
            torques = np.array([r.command(sp) for r, sp in zip(robots, applied)])
            if skipped:
                since += 1
            else:
                since = 1
                log.add(t=frame.time, **rec.columns(), truth=plant.truth_row(torques))
                cycles += 1
            frame = plant.step(torques)
            states = [r.state(frame) for r in robots]
            ticks += 1
            if progress is not None and ticks % 100 == 0:
                progress(frame.time, total, rec.phase)
        c = service.distributor.counters
        return RunResult(
            task=self.task, log=derive_truth(plant.expand_truth(log.arrays()), plant.cell), cycles=cycles,
            qp_solves=c.solves, qp_failures=c.failures,
            qp_fallbacks=c.fallbacks, qp_fast=c.fast, stop_reason=service.supervisor.stop_reason,
            saturated_cycles=[r.saturated for r in robots],
        )
