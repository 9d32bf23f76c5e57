"""The robots' safe hold keeps the squeeze when the service or one arm's controller is gone, deterministically (no
network): plant, robots and service in one lockstep loop through their handlers; at a tick the service stops
answering and both robots hold, or the UP6's controller stops and the plant's drives hold its arm while the
SV3X holds alone."""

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
"""[ticks] of holding after the loss."""


def true_squeeze_after_a_loss(gone_at: int, lost: str = "service", held_for: int = HELD_FOR,
                              then_braked_at: int | None = None) -> np.ndarray:
    """The true squeeze [N] on every tick of the loop; the service answers ticks before `gone_at` only.
    lost: "service" (both robots hold on that tick) or an arm's name (its controller answers no more, the
    drives hold its arm, the other robot holds alone). then_braked_at: the tick the drives take the other arm
    too (its torques late for their limit), both arms then held by their drives."""
    plant = PlantProcess(PlantNodeConfig(task=LAPS))
    robots = [RobotProcess(RobotNodeConfig(task=LAPS, arm=a)) for a in plant.arms]
    service = ServiceProcess(ServeConfig(task=LAPS, autostart=True))
    frames, setpoints = [MemoryPublisher() for _ in robots], [MemoryPublisher() for _ in robots]
    models, e_hash = cell_arm_models(Cell(CellConfig())), internal_map(len(robots))
    dead = None if lost == "service" else plant.arms.index(lost)
    squeeze = []
    for tick in range(gone_at + held_for):
        plant.publish_frame(frames)
        answers = [robot.on_sensors(frames[k].sent.pop(), None) for k, robot in enumerate(robots)]
        if tick < gone_at:
            for k, (state, _) in enumerate(answers):
                service.on_state(k, state, None)
            assert service.ready()
            service.cycle(setpoints)
            torques = [robot.on_setpoint(setpoints[k].sent.pop(), None) for k, robot in enumerate(robots)]
        elif tick == gone_at and dead is None:
            torques = [robot.start_hold("the service is gone") for robot in robots]
        elif tick == gone_at:
            plant.lose(f"robot/{lost}")
            torques = [None if k == dead else robot.peer_gone(f"robot/{lost}") for k, robot in enumerate(robots)]
        else:
            torques = [None if k == dead else torques for k, (_, torques) in enumerate(answers)]
        if tick == then_braked_at:
            plant.brakes.engage(1 - dead, "no torques for 20 ticks", plant.torques[1 - dead])
        for k, message in enumerate(torques):
            if message is not None and k not in plant.brakes.engaged:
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
    squeeze = true_squeeze_after_a_loss(gone_at)
    target = LAPS.internal_force
    assert abs(squeeze[gone_at - 1] - target) < 1.0, "the squeeze before the loss"
    held = squeeze[gone_at:]
    assert np.abs(held - target).max() <= 0.2 * target, (held.min(), held.max())
    assert abs(held[-1] - target) <= 0.02 * target, held[-1]


@pytest.mark.slow
@pytest.mark.parametrize("gone_at", [1500, 3700])
def test_both_arms_held_by_their_drives_keep_the_squeeze(gone_at):
    """The UP6's controller lost, the SV3X holding alone; 0.4 s later the SV3X's torques late past their limit
    (a starved core), so the drives hold both arms: the squeeze stays within 20 % and comes to rest (with
    both holds integrating it drifted to 25 N or to -1.5 N in 2.6 s)."""
    braked_at = gone_at + 400
    squeeze = true_squeeze_after_a_loss(gone_at, "up6", held_for=3000, then_braked_at=braked_at)
    target, both = LAPS.internal_force, squeeze[braked_at:]
    assert np.abs(both - target).max() <= 0.2 * target, (both.min(), both.max())
    assert np.ptp(both[-1000:]) <= 0.01 * target, both[-1000:]


@pytest.mark.slow
def test_the_two_holds_push_loops_stay_stable_with_a_fifth_more_gain(monkeypatch):
    """Both arms in their hold, each with its push loop on the one squeeze: stable with HOLD_FORCE_KP 20 % above
    its value (at 1.5 times it the squeeze swung by hundreds of newtons)."""
    import clients.robot.node as robot_node

    monkeypatch.setattr(robot_node, "HOLD_FORCE_KP", 1.2 * robot_node.HOLD_FORCE_KP)
    held = true_squeeze_after_a_loss(1500)[1500:]
    assert np.abs(held - LAPS.internal_force).max() <= 0.2 * LAPS.internal_force, (held.min(), held.max())


@pytest.mark.slow
@pytest.mark.parametrize("gone_at", [1000, 3700, 10100])
def test_an_arm_held_by_its_drives_and_one_holding_alone_keep_the_squeeze_within_20_percent(gone_at):
    """The UP6's controller gone in the move (at ticks where the stop dipped the squeeze most with the shared
    loop's gains): its drives hold it, the SV3X holds alone with HOLD_FORCE_KI_ALONE, the true squeeze stays
    within 20 % on every tick and ends within 2 %."""
    squeeze = true_squeeze_after_a_loss(gone_at, lost="up6")
    held = squeeze[gone_at:]
    assert np.abs(held - LAPS.internal_force).max() <= 0.2 * LAPS.internal_force, (held.min(), held.max())
    assert abs(held[-1] - LAPS.internal_force) <= 0.02 * LAPS.internal_force, held[-1]


@pytest.mark.slow
def test_a_lone_push_loop_stays_stable_with_a_fifth_more_gain(monkeypatch):
    """The SV3X's push loop the squeeze's only one: stable with HOLD_FORCE_KP 20 % and HOLD_FORCE_KI_ALONE 60 %
    above their values (at three times HOLD_FORCE_KP the squeeze swung by hundreds of newtons)."""
    import clients.robot.node as robot_node

    monkeypatch.setattr(robot_node, "HOLD_FORCE_KP", 1.2 * robot_node.HOLD_FORCE_KP)
    monkeypatch.setattr(robot_node, "HOLD_FORCE_KI_ALONE", 1.6 * robot_node.HOLD_FORCE_KI_ALONE)
    held = true_squeeze_after_a_loss(3700, lost="up6")[3700:]
    assert np.abs(held - LAPS.internal_force).max() <= 0.2 * LAPS.internal_force, (held.min(), held.max())
