"""The robots' safe hold keeps the squeeze when the service is gone, deterministically (no network): plant,
robots and service in one lockstep loop through their handlers; at a tick the service stops answering and
both robots enter their hold."""

from __future__ import annotations

import numpy as np
import pytest

from clients.plant.node import PlantNodeConfig, PlantProcess
from clients.robot.arm_model import cell_arm_models
from clients.robot.node import RobotNodeConfig, RobotProcess
from models.cell import Cell, CellConfig
from models.grasp import internal_map, squeeze_directions
from service.network.node import ServeConfig, ServiceProcess
from service.network.transport import MemoryPublisher
from tests.clients.runs.test_faults import LAPS

HELD_FOR = 1500
"""[ticks] of holding after the service is gone."""


def true_squeeze_after_the_service_goes(gone_at: int) -> np.ndarray:
    """The true squeeze [N] on every tick of the loop; the service answers ticks before `gone_at` only."""
    plant = PlantProcess(PlantNodeConfig(task=LAPS))
    robots = [RobotProcess(RobotNodeConfig(task=LAPS, arm=a)) for a in plant.arms]
    service = ServiceProcess(ServeConfig(task=LAPS, autostart=True))
    frames, setpoints = [MemoryPublisher() for _ in robots], [MemoryPublisher() for _ in robots]
    models, e_hash = cell_arm_models(Cell(CellConfig())), internal_map(len(robots))
    squeeze = []
    for tick in range(gone_at + HELD_FOR):
        plant.publish_frame(frames)
        answers = [robot.on_sensors(frames[k].sent.pop(), None) for k, robot in enumerate(robots)]
        if tick < gone_at:
            for k, (state, _) in enumerate(answers):
                service.on_state(k, state, None)
            assert service.ready()
            service.cycle(setpoints)
            torques = [robot.on_setpoint(setpoints[k].sent.pop(), None) for k, robot in enumerate(robots)]
        elif tick == gone_at:
            torques = [robot.start_hold("the service is gone") for robot in robots]
        else:
            torques = [torques for _, torques in answers]  # in the hold each frame is answered at once
        for k, message in enumerate(torques):
            plant.on_torques(k, message, None)
        assert plant.complete(), tick
        plant.step()
        true = plant.plant.true_state()
        wrenches = []
        for k, model in enumerate(models):
            model.update_kinematics(true.q[k])
            wrenches.append(model.grasp_wrench_from_sensor(true.wrench_sensor[k]))
        e = squeeze_directions(np.array([m.position for m in models]))[0]
        squeeze.append(float((e_hash @ np.ravel(wrenches))[:3] @ e))
    return np.array(squeeze)


@pytest.mark.slow
@pytest.mark.parametrize("gone_at", [1500, 6000])
def test_the_hold_settles_the_squeeze_within_20_percent(gone_at):
    """Gone in the move: the true squeeze stays within 20 % of the task's on every tick of the hold and ends
    within 2 %."""
    squeeze = true_squeeze_after_the_service_goes(gone_at)
    target = LAPS.internal_force
    assert abs(squeeze[gone_at - 1] - target) < 1.0, "the squeeze before the loss"
    held = squeeze[gone_at:]
    assert np.abs(held - target).max() <= 0.2 * target, (held.min(), held.max())
    assert abs(held[-1] - target) <= 0.02 * target, held[-1]


@pytest.mark.slow
def test_the_two_holds_push_loops_stay_stable_with_a_fifth_more_gain(monkeypatch):
    """Both arms in their hold, each with its push loop on the one squeeze: stable with HOLD_FORCE_KP 20 % above
    its value (at 1.5 times it the squeeze swung by hundreds of newtons)."""
    import clients.robot.node as robot_node

    monkeypatch.setattr(robot_node, "HOLD_FORCE_KP", 1.2 * robot_node.HOLD_FORCE_KP)
    held = true_squeeze_after_the_service_goes(1500)[1500:]
    assert np.abs(held - LAPS.internal_force).max() <= 0.2 * LAPS.internal_force, (held.min(), held.max())
