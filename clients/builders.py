"""The builders of a cell from a task: its plant, each arm's robot controller and the coordination service.

One place for the in-process runner, the processes over Zenoh, the benchmarks and the tests, so that every
way of running a task builds the same parts from it.
"""

from __future__ import annotations

from clients.plant.plant import PlantConfig
from clients.plant.sensors import SensorConfig
from clients.robot.arm_model import ArmModel
from clients.robot.controller import RobotController
from models.cell import Cell, CellConfig, MismatchConfig
from service.cooperation.task import TaskConfig
from service.coordination.coordinator import CoordinationService


def plant_config_for(task: TaskConfig, noise: bool = True, mismatch: bool = True, seed: int = 0) -> PlantConfig:
    """The plant a task runs on: its grasp and wall, sensor noise and the nominal mismatch (both on by default)."""
    cell = CellConfig(
        grasp=task.grasp, wall=task.wall, mismatch=MismatchConfig.nominal() if mismatch else MismatchConfig()
    )
    sensors = SensorConfig(seed=seed) if noise else SensorConfig.exact()
    return PlantConfig(cell=cell, sensors=sensors)


def build_robot(task: TaskConfig, cell: Cell, index: int, period: float) -> RobotController:
    """Arm `index`'s controller with the task's gains, on its Pinocchio model."""
    g = task.gains
    return RobotController(index, ArmModel(cell.specs[index], cell.world_T_base(index)), period, g.kp, g.kv, g.ki,
                           velocity_cutoff=g.velocity_cutoff)


def build_service(task: TaskConfig, cell: Cell, period: float) -> CoordinationService:
    """The coordination service for `task` on `cell`, one cycle every `period` [s]."""
    return CoordinationService.for_cell(task, cell, period)
