"""Benchmark of the plant: wall time of one control step of the whole cell.

The torques come from the gravity hold (computed outside the timed region),
so the cell does what it does in a run: both arms, the welded box, the sensors
with noise on.
"""

from __future__ import annotations

import platform
import time

import numpy as np

from clients.plant.plant import Plant, PlantConfig
from clients.robot.gravity_hold import GravityHold
from service.recording.stats import timing_stats

GOAL_MEDIAN_US = 50.0
"""The foundation issue's goal for the median step time [us]."""


def bench_plant(seconds: float = 5.0, warmup_steps: int = 200) -> dict:
    """Step the cell for `seconds` of simulated time; median, p99 and max wall time per step [us]."""
    plant = Plant(PlantConfig())
    hold = GravityHold(plant)
    frame = plant.reset()
    steps = int(round(seconds / plant.config.control_period))
    times = np.empty(steps)
    for _ in range(warmup_steps):
        frame = plant.step(hold.torques(frame))
    clock = time.perf_counter_ns
    for i in range(steps):
        tau = hold.torques(frame)
        t0 = clock()
        frame = plant.step(tau)
        times[i] = clock() - t0
    us = times / 1e3
    return {
        "benchmark": "plant_step",
        "steps": steps,
        "control_period_s": plant.config.control_period,
        "physics_timestep_s": plant.config.physics_timestep,
        "substeps": plant.config.substeps,
        **timing_stats(us),
        "mean_us": float(np.mean(us)),
        "goal_median_us": GOAL_MEDIAN_US,
        "goal_met": bool(np.median(us) <= GOAL_MEDIAN_US),
        "machine": {"python": platform.python_version(), "processor": platform.machine()},
    }
