"""What a run leaves: its per-cycle log, its counters, and the true values derived after it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from clients.robot.arm_model import cell_arm_models
from models.cell import Cell
from models.grasp import internal_map, squeeze_directions
from models.so3 import rotation_error
from service.cooperation.task import TaskConfig


def derive_truth(log: dict[str, np.ndarray], cell: Cell) -> dict[str, np.ndarray]:
    """Add the true values that take the arms' kinematics, after the run (from the true joint angles):

    grasp_true (n, arms, 6) each claw's wrench on the box at its grasp point; internal_true E# F_C;
    squeeze_true along the grasp line [N]; ref_rotation_error [rad] between reference and true rotation.
    """
    models = cell_arm_models(cell)
    e_hash = internal_map(len(models))
    grasp, internal, squeeze = [], [], []
    for q, sensor in zip(log["true_q"], log["wrench_sensor_true"]):
        wrenches = []
        for k, model in enumerate(models):
            model.update_kinematics(q[k])
            wrenches.append(model.grasp_wrench_from_sensor(sensor[k]))
        wrenches = np.array(wrenches)
        e = squeeze_directions(np.array([m.position for m in models]))[0]
        grasp.append(wrenches)
        internal.append(e_hash @ wrenches.ravel())
        squeeze.append(float(internal[-1][:3] @ e))
    out = dict(log)
    out["grasp_true"] = np.array(grasp)
    out["internal_true"] = np.array(internal)
    out["squeeze_true"] = np.array(squeeze)
    out["ref_rotation_error"] = np.array(
        [rotation_error(r, t) for r, t in zip(log["ref_rotation"], log["true_rotation"])]
    ).reshape(-1, 3)
    return out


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
    missing: list[str] = field(default_factory=list)  # a distributed run's: what its records lack, one line each
