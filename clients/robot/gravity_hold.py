"""Gravity compensation with the box's weight shared: the cell held still with no feedback.

Each arm's torque is its own bias (gravity and Coriolis, Pinocchio) plus J^T of
an upward force carrying its share of the box at its grasp point. The two
grasps sit symmetrically about the box's centre, so equal shares need no grasp
torque. This is the main job until the coordination layer exists, and the
reference for the holding and statics checks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clients.plant.plant import Plant
from clients.plant.sensors import SensorFrame
from clients.robot.arm_model import cell_arm_models
from models.arms import GRAVITY


class GravityHold:
    """Torques [N m] that hold every arm and an equal share of the box's weight."""

    def __init__(self, plant: Plant):
        cell = plant.cell
        self.arms = cell_arm_models(cell)
        share = cell.box.mass * GRAVITY / len(self.arms)
        self.wrench_share = np.array([0.0, 0.0, share, 0.0, 0.0, 0.0])

    def torques(self, frame: SensorFrame) -> np.ndarray:
        """One torque row per arm from the frame's joint readings."""
        out = np.empty((len(self.arms), self.arms[0].model.nv))
        for k, arm in enumerate(self.arms):
            arm.update(frame.q[k], frame.dq[k])
            out[k] = arm.bias + arm.torques_for_wrench(self.wrench_share)
        return out

    def grasp_wrenches(self, frame: SensorFrame) -> np.ndarray:
        """Each claw's wrench on the box [N; N m] at its grasp point, world axes, from the sensors."""
        return np.array([arm.grasp_wrench_from_sensor(frame.wrench_sensor[k]) for k, arm in enumerate(self.arms)])


@dataclass(frozen=True)
class HoldReport:
    """What holding still measured. Drifts [m] are the largest displacement from the start."""

    duration: float
    box_drift: float
    grasp_drift: float
    vertical_force_sum: float  # [N] mean over the last 100 ms, from the wrist sensors
    max_torque_ratio: float  # largest |tau| / limit over the run
    cycles: int


def run_hold(plant: Plant, controller: GravityHold, duration: float) -> HoldReport:
    """Hold for `duration` [s] from the plant's current state and measure drift and statics."""
    frame = plant.reset()
    start = plant.true_state().box_position
    controller.torques(frame)
    grasp_start = [arm.position.copy() for arm in controller.arms]
    cycles = int(round(duration / plant.config.control_period))
    tail = max(1, int(round(0.1 / plant.config.control_period)))
    box_drift = grasp_drift = torque_ratio = 0.0
    force_sums = []
    for i in range(cycles):
        tau = controller.torques(frame)
        torque_ratio = max(torque_ratio, float(np.max(np.abs(tau) / plant.torque_limits)))
        grasp_drift = max(
            grasp_drift, *(float(np.linalg.norm(a.position - p)) for a, p in zip(controller.arms, grasp_start))
        )
        frame = plant.step(tau)
        box_drift = max(box_drift, float(np.linalg.norm(plant.true_state().box_position - start)))
        if i >= cycles - tail:
            force_sums.append(float(np.sum(controller.grasp_wrenches(frame)[:, 2])))
    return HoldReport(duration, box_drift, grasp_drift, float(np.mean(force_sums)), torque_ratio, cycles)
