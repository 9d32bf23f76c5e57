"""A task the cell cannot hold is refused when it is loaded, with what binds and by how much."""

import numpy as np
import pytest

from clients.builders import plant_config_for
from models.cell import Cell
from models.errors import ConfigError
from service.cooperation.task import builtin_task
from service.coordination.coordinator import CoordinationService
from service.coordination.feasibility import check_feasible, peak_acceleration
from service.coordination.friction import FrictionSpec
from service.coordination.planner import Move, rectangle_moves


def _check(**update):
    task = builtin_task("frictional" if update.get("grasp") == "frictional" else "rectangle").model_copy(
        update=update)
    CoordinationService.check_task(task, Cell(plant_config_for(task).cell))


def test_the_built_in_tasks_can_be_held():
    for name in ("rectangle", "wall", "frictional"):
        task = builtin_task(name)
        CoordinationService.check_task(task, Cell(plant_config_for(task).cell))


def test_a_squeeze_beyond_an_arms_capacity_is_refused_naming_the_arm():
    with pytest.raises(ConfigError, match=r"internal_force 30 N: the sv3x can push 29\.43 N along the grasp line "
                                          r"\(its capacity, 3 kg x g per axis\), 0\.57 N too little"):
        _check(internal_force=30.0)


def test_a_squeeze_too_small_for_the_pads_to_hold_the_box_is_refused_with_the_least_that_would():
    with pytest.raises(ConfigError, match=r"internal_force 20 N: the pads hold 10\.18 N by friction .* the box needs "
                                          r"13\.09 N \(1\.3 kg at up to 0\.26 m/s\^2 besides g\): at least 25\.70 N"):
        _check(grasp="frictional", internal_force=20.0)
    _check(grasp="frictional", internal_force=26.0)  # above the least: held


def test_a_box_heavier_than_the_arms_carry_together_is_refused():
    points = np.array([[-0.065, 0.0, 0.0], [0.065, 0.0, 0.0]])
    moves = rectangle_moves(0.2, 0.15, 0.1, 0.3, 1)
    check_feasible(10.0, 8.0, points, [3.0, 6.0], ["sv3x", "up6"], moves, None)  # 8 kg of 9
    with pytest.raises(ConfigError, match=r"the box needs up to 99\.43 N \(10 kg at up to 0\.13 m/s\^2 besides "
                                          r"g\): the arms carry 88\.29 N together"):
        check_feasible(10.0, 10.0, points, [3.0, 6.0], ["sv3x", "up6"], moves, None)
    with pytest.raises(ConfigError, match="need at least 2 N of normal force"):
        check_feasible(1.0, 0.1, points, [3.0, 6.0], ["sv3x", "up6"], moves, FrictionSpec(0.6, 0.01, 0.03, 2.0))


def test_the_peak_acceleration_of_a_minimum_jerk_move():
    """A single minimum-jerk move of d in T peaks at 10 / sqrt(3) d / T^2."""
    move = Move(start=0.0, duration=2.0, displacement=np.array([0.0, 0.3, 0.0]))
    assert peak_acceleration([move], samples=20001) == pytest.approx(10 / np.sqrt(3) * 0.3 / 4.0, rel=1e-4)
