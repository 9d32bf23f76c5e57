"""The robot controller process's bookkeeping between messages (no network): which setpoint a frame's
torques apply, in lockstep and pipelined, on the C path and on the Python path."""

import numpy as np
import pytest

from clients.plant.node import PlantNodeConfig, PlantProcess
from clients.robot.node import RobotNodeConfig, RobotProcess
from service.cooperation.clock import Clock
from service.cooperation.task import builtin_task
from service.network.transport import MemoryPublisher
from service.wire.messages import ArmSetpoint
from service.wire.protocol import Decoder, Kind, encode_body

TASK = builtin_task("rectangle")


def _setpoint(tick: int, proc: RobotProcess) -> tuple[bytes, ArmSetpoint]:
    """A setpoint of `tick` a little off the arm's current grasp pose, so that each tick's torques differ: the
    message, and the setpoint as the robot decodes it."""
    pose = proc.controller.model.pose.copy()
    pose[:3, 3] += 1e-4 * (tick + 1)
    setpoint = ArmSetpoint(pose, np.zeros(6), np.zeros(6), np.array([0.0, 0.0, -6.4, 0.0, 0.0, 0.0]))
    body = setpoint.wire_body()
    return encode_body(Kind.ARM_SETPOINT, tick, tick * 1e-3, proc.index, body), ArmSetpoint.from_wire_body(body)


def _torques(message: bytes | None) -> np.ndarray | None:
    """The torques a TORQUE_COMMAND message carries (None for no message)."""
    return None if message is None else Decoder(Kind.TORQUE_COMMAND).decode(message).body


class _Cell:
    """A plant process, the arm's controller process on `clock`, and a twin controller applied by hand."""

    def __init__(self, clock: Clock, native: bool):
        self.plant = PlantProcess(PlantNodeConfig(task=TASK))
        self.robot = RobotProcess(RobotNodeConfig(task=TASK, arm="sv3x", clock=clock), native=native)
        if native and self.robot.native is None:
            pytest.skip("no C compiler here: the C path does not build")
        self.twin = RobotProcess(RobotNodeConfig(task=TASK, arm="sv3x"), native=False).controller
        self.frames = [MemoryPublisher(), MemoryPublisher()]

    def frame(self):
        """Publish the plant's current frame: the robot's answer to it, and the twin's state from it."""
        self.plant.publish_frame(self.frames)
        message = self.frames[self.robot.index].sent[-1]
        body = self.plant.frame.readings[self.robot.index]
        self.twin.state_from(body[0:6], body[6:12], body[12:18])
        return _torques(self.robot.on_sensors(message, None)[1])

    def step(self, torques: np.ndarray) -> None:
        self.plant.torques[:] = 0.0
        self.plant.torques[self.robot.index] = torques
        self.plant.step()


NATIVE = pytest.mark.parametrize("native", [True, False], ids=["c", "python"])


@NATIVE
def test_pipelined_torques_of_tick_k_apply_the_setpoint_of_tick_k_minus_one_whichever_comes_first(native):
    cell = _Cell(Clock.PIPELINED, native)
    robot = cell.robot
    setpoints = {}
    assert cell.frame() is None, "tick 0 waits for its own setpoint"
    message, setpoints[0] = _setpoint(0, robot)
    torques = _torques(robot.on_setpoint(message, None))
    np.testing.assert_array_equal(torques, cell.twin.command(setpoints[0]))
    cell.step(torques)
    # tick 1: its setpoint (tick 0's) is in: answered with the frame
    torques = cell.frame()
    np.testing.assert_array_equal(torques, cell.twin.command(setpoints[0]))
    message, setpoints[1] = _setpoint(1, robot)
    assert _torques(robot.on_setpoint(message, None)) is None, "tick 1's setpoint is for tick 2"
    cell.step(torques)
    torques = cell.frame()
    np.testing.assert_array_equal(torques, cell.twin.command(setpoints[1]))
    cell.step(torques)
    # tick 3 before tick 2's setpoint: answered when it comes
    assert cell.frame() is None and robot.silent_since is not None
    message, setpoints[2] = _setpoint(2, robot)
    torques = _torques(robot.on_setpoint(message, None))
    np.testing.assert_array_equal(torques, cell.twin.command(setpoints[2]))
    assert robot.silent_since is None and robot.late == 0 and robot.commands == 4
    cell.step(torques)
    # tick 4, its setpoint (tick 3's) lost: tick 4's own is kept for tick 5, never applied to tick 4 (in a
    # cell the robot holds after hold_after, 1 s, before the plant's deadline, 2 s, steps on: the rule is what
    # keeps a pipelined run deterministic whatever the timeouts)
    assert cell.frame() is None
    message, setpoints[4] = _setpoint(4, robot)
    assert _torques(robot.on_setpoint(message, None)) is None
    cell.step(torques)  # the plant's deadline passed: the last torques again
    np.testing.assert_array_equal(cell.frame(), cell.twin.command(setpoints[4]))


@NATIVE
def test_lockstep_torques_of_tick_k_apply_the_setpoint_of_tick_k(native):
    cell = _Cell(Clock.LOCKSTEP, native)
    robot = cell.robot
    for tick in range(3):
        assert cell.frame() is None
        message, setpoint = _setpoint(tick, robot)
        torques = _torques(robot.on_setpoint(message, None))
        np.testing.assert_array_equal(torques, cell.twin.command(setpoint))
        cell.step(torques)
    assert robot.late == 0 and robot.commands == 3


@NATIVE
@pytest.mark.parametrize("clock", [Clock.PIPELINED, Clock.LOCKSTEP])
def test_a_frame_whose_setpoint_never_comes_starts_the_hold_clock(clock, native):
    cell = _Cell(clock, native)
    robot = cell.robot
    assert cell.frame() is None
    message, _ = _setpoint(0, robot)
    cell.step(_torques(robot.on_setpoint(message, None)))
    if clock == Clock.PIPELINED:
        cell.step(cell.frame())  # tick 1 applies tick 0's setpoint
    assert cell.frame() is None and robot.silent_since is not None
