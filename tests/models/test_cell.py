"""The cell: validated configuration, arms placed on the box, the workspace along the rectangle."""

import numpy as np
import pytest
from pydantic import ValidationError

from models.cell import ArmPlacement, Cell, CellConfig, WallConfig
from models.workspace import rectangle_report


def test_nominal_grasp_frames_meet_the_box_grasp_frames():
    cell = Cell()
    box = cell.world_T_box_nominal()
    for k in range(2):
        expected = box @ cell.box_T_grasp(k)
        np.testing.assert_allclose(cell.grasp_pose_world(k, cell.q_nominal[k]), expected, atol=1e-9)


def test_rectangle_is_well_inside_the_workspace():
    report = rectangle_report(CellConfig(), size_y=0.20, size_z=0.15)
    for arm in report.arms:
        assert arm.worst_condition < 50.0, arm
        assert arm.min_margin_deg > 15.0, arm


def test_arm_order_is_checked():
    with pytest.raises(ValidationError, match="arms\\[0\\] must stand on the -x side"):
        CellConfig(
            arms=(
                ArmPlacement(arm="sv3x", base_position=(1.0, 0, 0), base_yaw=0.0),
                ArmPlacement(arm="up6", base_position=(-1.0, 0, 0), base_yaw=0.0),
            )
        )


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("stiffness", -1.0, "greater than 0"),
        ("friction", 3.0, "less than or equal to 2"),
        ("normal", (0.0, 0.0, 0.0), "non-zero"),
    ],
)
def test_bad_wall_is_refused_naming_the_field(field, value, words):
    with pytest.raises(ValidationError) as info:
        WallConfig(**{field: value})
    text = str(info.value)
    assert field in text and words in text


def test_unknown_field_is_refused():
    with pytest.raises(ValidationError, match="grip"):
        CellConfig(grip="rigid")


def test_cell_mjcf_has_welds_only_for_the_rigid_grasp():
    assert "<weld" in Cell(CellConfig(grasp="rigid")).mjcf(0.001)
    frictional = Cell(CellConfig(grasp="frictional")).mjcf(0.001)
    assert "<weld" not in frictional and 'contype="2"' in frictional
