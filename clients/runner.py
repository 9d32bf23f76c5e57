"""The in-process runner: plant, robot controllers and coordination service wired by direct calls.

One cycle: the plant's sensor frame -> each robot controller's arm state ->
the service's setpoints -> each robot controller's torques -> the plant steps
one period. The runner records the time series (true values from the
simulation beside what the controllers measured) for the report.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from clients.plant.plant import Plant, PlantConfig
from clients.plant.sensors import SensorConfig
from clients.robot.arm_model import cell_arm_models
from clients.robot.controller import RobotController
from models.cell import CellConfig, MismatchConfig
from models.grasp import internal_map, squeeze_directions
from models.so3 import rotation_error
from service.coordinator import CoordinationService
from service.distributor import FrictionSpec
from service.task import TaskConfig

FRICTION_MARGIN = 0.6
"""Share of the pads' friction coefficient the load distributor may plan with."""


def plant_config_for(task: TaskConfig, noise: bool = True, mismatch: bool = True, seed: int = 0) -> PlantConfig:
    """The plant a task runs on: its grasp and wall, sensor noise and the nominal mismatch (both on by default)."""
    cell = CellConfig(
        grasp=task.grasp, wall=task.wall, mismatch=MismatchConfig.nominal() if mismatch else MismatchConfig()
    )
    sensors = SensorConfig(seed=seed) if noise else SensorConfig.exact()
    return PlantConfig(cell=cell, sensors=sensors)


@dataclass
class RunLog:
    """Per-cycle arrays of a run (first axis: cycle). Units SI, world frame."""

    columns: dict[str, list] = field(default_factory=dict)

    def add(self, **values) -> None:
        for key, value in values.items():
            self.columns.setdefault(key, []).append(value)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.columns.items()}


@dataclass
class RunResult:
    task: TaskConfig
    log: dict[str, np.ndarray]
    cycles: int
    qp_solves: int
    qp_failures: int
    qp_fallbacks: int
    qp_fast: int
    stop_reason: str | None
    saturated_cycles: list[int]


class InProcessCell:
    """The whole system in one process: build it, then `run()`."""

    def __init__(self, task: TaskConfig, plant_config: PlantConfig):
        self.task = task
        self.plant = Plant(plant_config)
        cell = self.plant.cell
        period = plant_config.control_period
        g = task.gains
        self.robots = [
            RobotController(k, model, period, g.kp, g.kv, g.ki) for k, model in enumerate(cell_arm_models(cell))
        ]
        friction = None
        if task.grasp == "frictional":
            claw = cell.specs[0].claw
            # the distributor plans with FRICTION_MARGIN of the pads' mu: the internal-force loop is not exact
            friction = FrictionSpec(mu=FRICTION_MARGIN * cell.config.pad_friction, torsion=0.01,
                                    pad_half_size=claw.pad_half_size, min_normal=2.0)
        self.service = CoordinationService(
            task, cell.box, [cell.box_T_grasp(k) for k in range(len(cell.specs))],
            [s.rated_payload for s in cell.specs], period, friction,
        )
        self.period = period

    def run(self, progress: Callable[[float, float, str], None] | None = None, max_seconds: float = 600.0) -> RunResult:
        """Run the task to its end (or max_seconds of simulated time); progress(t, total, phase) now and then."""
        plant, robots, service = self.plant, self.robots, self.service
        frame = plant.reset()
        for r in robots:
            r.reset()
        states = [r.state(frame) for r in robots]
        service.start(frame.time, states)
        log = RunLog()
        e_hash = internal_map(len(robots))
        total = service.supervisor.total
        cycles = 0
        while not service.done and frame.time < max_seconds:
            setpoints, rec = service.cycle(frame.time, states)
            torques = np.array([r.command(sp) for r, sp in zip(robots, setpoints)])
            truth = plant.true_state()
            true_wrenches = np.array(
                [r.model.grasp_wrench_from_sensor(truth.wrench_sensor[k]) for k, r in enumerate(robots)]
            )
            points = np.array([s.pose[:3, 3] for s in states])
            e = squeeze_directions(points)[0]
            true_internal = e_hash @ true_wrenches.ravel()
            log.add(
                t=frame.time,
                phase=rec.phase,
                mode=rec.mode,
                ref_position=rec.ref_position,
                ref_rotation_error=rotation_error(rec.ref_rotation, truth.box_rotation),
                true_position=truth.box_position,
                measured_position=rec.object_position,
                measured_rotation=rec.object_rotation,
                measured_twist=rec.object_twist,
                measured_object_wrench=rec.object_wrench,
                true_twist=truth.box_twist,
                grasp_command=rec.grasp_command,
                grasp_measured=rec.grasp_measured,
                grasp_true=true_wrenches,
                squeeze_desired=rec.squeeze_desired,
                squeeze_measured=rec.squeeze_measured,
                squeeze_true=float(true_internal[:3] @ e),
                internal_true=true_internal,
                env_command=rec.env_command,
                env_estimate=rec.env_estimate,
                env_true=truth.wall_force,
                wrench_command=rec.wrench_command,
                qp_status=rec.qp_status,
                qp_iterations=rec.qp_iterations,
                qp_time_us=rec.qp_time_us,
                fallback=rec.fallback,
                torques=torques,
            )
            frame = plant.step(torques)
            states = [r.state(frame) for r in robots]
            cycles += 1
            if progress is not None and cycles % 100 == 0:
                progress(frame.time, total, rec.phase)
        c = service.distributor.counters
        return RunResult(
            task=self.task, log=log.arrays(), cycles=cycles, qp_solves=c.solves, qp_failures=c.failures,
            qp_fallbacks=c.fallbacks, qp_fast=c.fast, stop_reason=service.supervisor.stop_reason,
            saturated_cycles=[r.saturated for r in robots],
        )
