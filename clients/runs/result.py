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
    squeeze_true along the grasp line [N]; ref_rotation_error [rad] between reference and true rotation;
    box_in_claw (n, arms, 3) the box's centre in each grasp frame [m] (its x, y: along the pad, where a
    slip shows); friction_ratio_true (n, arms) each claw's tangential over normal force on the box (z of the
    grasp frame is the pad's normal into the box; NaN where it does not push, and for a welded grasp, whose
    claws hold by the weld).
    """
    frictional = cell.config.grasp == "frictional"
    models = cell_arm_models(cell)
    e_hash = internal_map(len(models))
    grasp, internal, squeeze, in_claw, ratio = [], [], [], [], []
    for q, sensor, box in zip(log["true_q"], log["wrench_sensor_true"], log["true_position"]):
        wrenches, where, ratios = [], [], []
        for k, model in enumerate(models):
            model.update_kinematics(q[k])
            wrench = model.grasp_wrench_from_sensor(sensor[k])
            wrenches.append(wrench)
            where.append(model.rotation.T @ (box - model.position))
            local = model.rotation.T @ wrench[:3]  # the claw's force on the box in its grasp frame
            ratios.append(float(np.hypot(local[0], local[1]) / local[2]) if frictional and local[2] > 0.0
                          else np.nan)
        ratio.append(ratios)
        wrenches = np.array(wrenches)
        e = squeeze_directions(np.array([m.position for m in models]))[0]
        grasp.append(wrenches)
        in_claw.append(where)
        internal.append(e_hash @ wrenches.ravel())
        squeeze.append(float(internal[-1][:3] @ e))
    out = dict(log)
    out["grasp_true"] = np.array(grasp)
    out["internal_true"] = np.array(internal)
    out["squeeze_true"] = np.array(squeeze)
    out["box_in_claw"] = np.array(in_claw)
    out["friction_ratio_true"] = np.array(ratio)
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
