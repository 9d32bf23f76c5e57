"""Physical bounds on the wire: a clean cell's values lie within them, a forged value does not."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from models.cell import Cell, CellConfig
from service.wire.bounds import FORCE_RANGE, BodyBounds, WireBounds
from service.wire.protocol import LAYOUTS, Kind

BOUNDS = WireBounds.for_cell(Cell(CellConfig()))
ARM_KINDS = (Kind.SENSOR_FRAME, Kind.TORQUE_COMMAND, Kind.ARM_STATE, Kind.ARM_SETPOINT)


def _inside(kind: Kind, arm: int) -> np.ndarray:
    """A body in the middle of its bounds, its quaternions unit ones."""
    bounds = BOUNDS.of(kind, arm)
    body = (bounds.low + bounds.high) / 2.0
    for at in bounds.quaternions:
        body[at : at + 4] = (1.0, 0.0, 0.0, 0.0)
    return body


@pytest.mark.parametrize("kind", ARM_KINDS)
@pytest.mark.parametrize("arm", [0, 1])
def test_every_arm_kind_has_bounds_for_every_float(kind, arm):
    bounds = BOUNDS.of(kind, arm)
    assert bounds.low.shape == bounds.high.shape == (LAYOUTS[kind].size,)
    assert BOUNDS.admits(kind, arm, _inside(kind, arm))


@pytest.mark.parametrize("kind", ARM_KINDS)
@given(at=st.integers(min_value=0, max_value=66),
       value=st.one_of(st.floats(min_value=1e4, max_value=1e308), st.floats(min_value=-1e308, max_value=-1e4)))
def test_a_huge_number_anywhere_is_refused(kind, at, value):
    body = _inside(kind, 0)
    body[at % body.size] = value
    assert not BOUNDS.admits(kind, 0, body)


def test_a_quaternion_that_is_not_a_unit_one_is_refused():
    body = _inside(Kind.ARM_SETPOINT, 1)
    at = LAYOUTS[Kind.ARM_SETPOINT].offset("pose") + 3
    body[at : at + 4] = (0.0, 0.0, 0.0, 0.0)  # finite, within +-1 each, and no rotation
    assert not BOUNDS.admits(Kind.ARM_SETPOINT, 1, body)
    body[at : at + 4] = (0.5, 0.5, 0.5, 0.5)
    assert BOUNDS.admits(Kind.ARM_SETPOINT, 1, body)


def test_torques_beyond_the_arms_limits_are_refused():
    cell = Cell(CellConfig())
    limits = cell.specs[1].torque_limits
    assert BOUNDS.admits(Kind.TORQUE_COMMAND, 1, limits.copy())
    over = limits.copy()
    over[0] *= 1.001
    assert not BOUNDS.admits(Kind.TORQUE_COMMAND, 1, over)


def test_a_wrench_beyond_the_sensors_full_scale_is_refused():
    body = _inside(Kind.SENSOR_FRAME, 0)
    body[LAYOUTS[Kind.SENSOR_FRAME].slice("wrench_sensor")][2] = FORCE_RANGE * 1.01
    assert not BOUNDS.admits(Kind.SENSOR_FRAME, 0, body)


def test_an_arm_the_cell_has_not_admits_nothing():
    assert not BOUNDS.admits(Kind.TORQUE_COMMAND, 2, np.zeros(6))


def test_bounds_that_cross_are_refused():
    with pytest.raises(ValueError, match="low <= high"):
        BodyBounds(np.ones(3), np.zeros(3))
