"""How well the cell's arms can follow the box around its rectangle in the world Y-Z plane.

For box poses along the rectangle's edges (centred on the nominal box centre,
orientation fixed) each arm's grasp inverse kinematics is tracked from the
nominal posture; the report gives each arm's worst Jacobian condition number
(angular rows scaled by CONDITION_LENGTH) and its smallest joint-limit margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.cell import Cell, CellConfig
from models.dh import geometric_jacobian
from models.ik import scaled_condition

CONDITION_LENGTH = 0.5
"""[m] length that makes a radian commensurate with a metre in the condition number."""


@dataclass(frozen=True)
class ArmWorkspace:
    """One arm along the path: worst condition number, smallest margin [deg] and at which joint (1-based)."""

    name: str
    worst_condition: float
    min_margin_deg: float
    min_margin_joint: int
    q_path: np.ndarray


@dataclass(frozen=True)
class WorkspaceReport:
    size_y: float
    size_z: float
    arms: tuple[ArmWorkspace, ...]


def rectangle_points(size_y: float, size_z: float, per_edge: int) -> np.ndarray:
    """Offsets (y, z) [m] around a rectangle centred at 0, corners included, closed."""
    corners = np.array(
        [[-size_y / 2, -size_z / 2], [size_y / 2, -size_z / 2], [size_y / 2, size_z / 2], [-size_y / 2, size_z / 2]]
    )
    points = []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        for s in np.linspace(0.0, 1.0, per_edge, endpoint=False):
            points.append((1.0 - s) * a + s * b)
    points.append(corners[0])
    return np.array(points)


def rectangle_report(
    config: CellConfig, size_y: float = 0.20, size_z: float = 0.15, per_edge: int = 10
) -> WorkspaceReport:
    """Track both arms' IK around the rectangle and report conditioning and joint-limit margins."""
    cell = Cell(config)
    arms = []
    for k, spec in enumerate(cell.specs):
        q = cell.q_nominal[k]
        worst_cond, min_margin, min_joint, path = 0.0, np.inf, 0, []
        for dy, dz in rectangle_points(size_y, size_z, per_edge):
            pose = cell.world_T_box_nominal()
            pose[1, 3] += dy
            pose[2, 3] += dz
            q = cell.grasp_ik(k, pose, q)
            path.append(q)
            jacobian = geometric_jacobian(spec.dh, q, cell.flange_T_grasp(k))
            worst_cond = max(worst_cond, scaled_condition(jacobian, CONDITION_LENGTH))
            margins = np.minimum(q - spec.lower, spec.upper - q)
            if margins.min() < min_margin:
                min_margin, min_joint = float(margins.min()), int(np.argmin(margins)) + 1
        arms.append(ArmWorkspace(spec.name, worst_cond, float(np.degrees(min_margin)), min_joint, np.array(path)))
    return WorkspaceReport(size_y, size_z, tuple(arms))
