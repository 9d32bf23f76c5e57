"""The grasp's true slip and friction ratio, as a run's summary gives them, on hand-built logs; and on a
run of the box in the frictional grasp, where they must agree with the plant."""

import numpy as np
import pytest

from clients.builders import plant_config_for
from clients.runs.in_process import InProcessCell
from clients.runs.report import grasp_truth_summary, summarize
from service.cooperation.task import RectanglePath, builtin_task


def test_slip_is_the_largest_travel_along_a_pad_since_the_move_began():
    cycles = 50
    move = np.r_[np.zeros(10, bool), np.ones(cycles - 10, bool)]
    in_claw = np.zeros((cycles, 2, 3))
    in_claw[:, 0, 2] = np.linspace(0.0, 1e-3, cycles)  # along the normal: pad compression, not slip
    in_claw[:5, 1, 0] = 5e-3  # before the move: not counted
    in_claw[30:, 1, :2] = [3e-4, 4e-4]  # 0.5 mm along the second pad
    ratio = np.full((cycles, 2), 0.2)
    ratio[20, 0], ratio[3, 1], ratio[25, 1] = 0.45, 0.9, np.nan  # the 0.9 is before the move
    summary = grasp_truth_summary({"box_in_claw": in_claw, "friction_ratio_true": ratio}, move)
    assert summary["slip_mm"]["max"] == pytest.approx(0.5)
    assert summary["friction_ratio_max"] == pytest.approx(0.45)


@pytest.mark.slow
def test_a_frictional_run_reports_its_grasp_within_the_pads_friction():
    task = builtin_task("frictional").model_copy(update={"path": RectanglePath(width=0.04, height=0.03)})
    result = InProcessCell(task, plant_config_for(task)).run()
    summary = summarize(result, None)
    assert summary["grasp"] == "frictional" and summary["mu"] == 0.6
    assert 0.0 < summary["friction_ratio_max"] < summary["mu"]  # the box carried: no claw beyond its cone
    assert summary["slip_mm"]["max"] < 1.0
    assert summary["qp"]["failures"] == 0 and summary["qp"]["fallbacks"] == 0
