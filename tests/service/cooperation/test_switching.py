"""Switched priority: near slip the internal force comes first, and the commanded wrenches blend, never jump."""

import numpy as np

from models.cell import Cell, CellConfig
from service.cooperation.task import builtin_task
from service.coordination.coordinator import BLEND_TIME, CoordinationService
from service.coordination.friction import FrictionSpec
from service.wire.messages import ArmState
from solvers.priority import Priority

PERIOD = 0.001


class PriorityStub:
    """A distributor whose answer says which priority asked: zeros for hic_first, ones for internal_first."""

    def __init__(self):
        from service.coordination.distributor import DistributorCounters

        self.counters = DistributorCounters()
        self.last_result = None

    def distribute(self, states, center, wrench, internal, priority, weights=(1.0, 1.0), secondary=False,
                   fast=None):
        value = 0.0 if priority == Priority.HIC_FIRST else 1.0
        return np.full((len(states), 6), value), None, False


def _states(cell, tangential):
    out = []
    for k in range(2):
        pose = cell.world_T_box_nominal() @ cell.box_T_grasp(k)
        r = pose[:3, :3]
        force = 20.0 * r[:, 2] + tangential * r[:, 0]  # 20 N into the box, some along the pad
        out.append(ArmState(pose, np.zeros(6), np.r_[force, 0, 0, 0], np.eye(6), -1e3 * np.ones(6), 1e3 * np.ones(6)))
    return out


SLOPE = 0.6 / np.sqrt(2.0)
"""The friction pyramid's slope for the pads' mu of 0.6."""


def _service(task):
    """A coordination service for the frictional cell whose distributor says which priority asked."""
    cell = Cell(CellConfig(grasp="frictional"))
    friction = FrictionSpec(mu=0.6, torsion=0.01, pad_half_size=0.03, min_normal=2.0)
    service = CoordinationService(task, cell.box, [cell.box_T_grasp(k) for k in range(2)], [3.0, 6.0], PERIOD,
                                  friction)
    service.distributor = PriorityStub()
    return cell, service


def test_near_slip_switches_to_internal_first_and_blends():
    task = builtin_task("frictional")
    cell, service = _service(task)
    slope = SLOPE
    safe, near_slip = _states(cell, 0.3 * slope * 20.0), _states(cell, 0.9 * slope * 20.0)
    service.start(safe)
    commands, priorities = [], []
    for k in range(1200):
        states = safe if k < 700 else near_slip  # the squeeze phase is over by then: desired 28 N
        _, rec = service.cycle(states)
        commands.append(rec.grasp_command[0, 0])
        priorities.append(rec.priority)
    assert priorities[699] == Priority.HIC_FIRST and priorities[-1] == Priority.INTERNAL_FIRST
    steps = np.abs(np.diff(commands))
    # from 0 to 1 over BLEND_TIME, never more than one cycle's share at once
    assert commands[699] == 0.0 and commands[-1] == 1.0
    assert steps.max() <= PERIOD / BLEND_TIME + 1e-9
    switch = priorities.index(Priority.INTERNAL_FIRST)
    assert 0.3 <= commands[switch + int(BLEND_TIME / PERIOD) // 2] <= 0.7  # half-way through the blend


def test_no_switch_when_the_desired_squeeze_is_below_what_the_load_needs():
    task = builtin_task("frictional").model_copy(update={"internal_force": 5.0})
    cell, service = _service(task)
    slope = SLOPE
    near_slip = _states(cell, 0.9 * slope * 20.0)
    service.start(near_slip)
    for k in range(800):
        _, rec = service.cycle(near_slip)
    assert rec.priority == Priority.HIC_FIRST  # putting a 5 N squeeze first would drop the box
