"""Benchmark of the control cycle: the service's cycle, each robot controller's, the plant's, the whole loop.

Runs the in-process loop on a short rectangle (noise and mismatch on) and
times each part of every cycle with perf_counter_ns; the loop rate is cycles
per second of wall time with nothing but the three parts (no logging).
"""

from __future__ import annotations

import time

import numpy as np

from clients.builders import plant_config_for
from clients.runs.in_process import InProcessCell
from service.cooperation.task import RectanglePath, TaskConfig
from service.recording.stats import timing_stats

GOALS = {"service_p99_us": 150.0, "robot_p99_us": 60.0, "loop_cycles_per_s": 5000.0}
"""The solver issue's goals for the cycle budget."""


def _stats(ns: list[int]) -> dict[str, float]:
    # ns / 1e3 first, not scale=1e-3: times 1e-3 rounds some samples differently from a division by 1e3
    return timing_stats(np.asarray(ns, dtype=float) / 1e3)


def bench_cycle(width: float = 0.06, height: float = 0.04) -> dict:
    """Time every part of the cycle over a short rectangle; median, p99, max [us] and the loop rate."""
    task = TaskConfig(path=RectanglePath(width=width, height=height))
    cell = InProcessCell(task, plant_config_for(task))
    plant, robots, service = cell.plant, cell.robots, cell.service
    clock = time.perf_counter_ns
    frame = plant.reset()
    for r in robots:
        r.reset()
    states = [r.state(frame) for r in robots]
    service.start(states)
    t_service, t_plant = [], []
    t_robot = [[] for _ in robots]
    start = clock()
    cycles = 0
    while not service.done:
        t0 = clock()
        setpoints, _ = service.cycle(states)
        t1 = clock()
        torques = []
        for k, (r, sp) in enumerate(zip(robots, setpoints)):
            a = clock()
            torques.append(r.command(sp))
            t_robot[k].append(clock() - a)
        t2 = clock()
        frame = plant.step(np.array(torques))
        t3 = clock()
        for k, r in enumerate(robots):
            a = clock()
            states[k] = r.state(frame)
            t_robot[k][-1] += clock() - a
        t_service.append(t1 - t0)
        t_plant.append(t3 - t2)
        cycles += 1
    wall = (clock() - start) / 1e9
    report = {
        "benchmark": "cycle",
        "cycles": cycles,
        "service": _stats(t_service),
        "robots": {robots[k].model.spec.name: _stats(t) for k, t in enumerate(t_robot)},
        "plant": _stats(t_plant),
        "loop_cycles_per_s": cycles / wall,
        "qp_fast_path_share": service.distributor.counters.fast / max(1, service.distributor.counters.solves),
        "goals": GOALS,
    }
    report["goals_met"] = {
        "service_p99_us": report["service"]["p99_us"] <= GOALS["service_p99_us"],
        "robot_p99_us": all(r["p99_us"] <= GOALS["robot_p99_us"] for r in report["robots"].values()),
        "loop_cycles_per_s": report["loop_cycles_per_s"] >= GOALS["loop_cycles_per_s"],
    }
    return report
