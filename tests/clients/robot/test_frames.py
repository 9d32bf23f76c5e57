"""The robot controller's C path (clients/robot/native_frames.py) against its Python path: the same messages
out, byte for byte, over a closed loop with the plant, and the same refusals of malformed messages."""

import functools
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clients.plant.node import PlantNodeConfig, PlantProcess
from clients.robot.node import RobotNodeConfig, RobotProcess
from service.cooperation.clock import Clock
from service.cooperation.task import builtin_task
from service.network.transport import MemoryPublisher
from service.wire.messages import ArmSetpoint
from service.wire.protocol import HEADER, Decoder, Kind, ProtocolError, encode_body

TASK = builtin_task("rectangle")


def _pair(clock: Clock = Clock.LOCKSTEP, arm: str = "up6") -> tuple[RobotProcess, RobotProcess]:
    c = RobotProcess(RobotNodeConfig(task=TASK, arm=arm, clock=clock), native=True)
    if c.native is None:
        pytest.skip("no C compiler here: the C path does not build")
    return c, RobotProcess(RobotNodeConfig(task=TASK, arm=arm, clock=clock), native=False)


def _setpoint(robot: RobotProcess, tick: int, wrench_z: float = -6.4) -> bytes:
    """A setpoint of `tick` a little off the arm's grasp pose."""
    pose = robot.controller.model.pose.copy()
    pose[:3, 3] += 1e-4 * (tick + 1)
    sp = ArmSetpoint(pose, np.full(6, 1e-3), np.zeros(6), np.array([0.0, 0.0, wrench_z, 0.0, 0.0, 0.1]))
    return encode_body(Kind.ARM_SETPOINT, tick, tick * 1e-3, robot.index, sp.wire_body())


@pytest.mark.parametrize("clock", [Clock.LOCKSTEP, Clock.PIPELINED])
def test_the_c_path_sends_the_python_paths_bytes_over_a_closed_loop(clock):
    c, py = _pair(clock)
    plant = PlantProcess(PlantNodeConfig(task=TASK))
    frames = [MemoryPublisher(), MemoryPublisher()]
    k = c.index
    for tick in range(40):
        plant.publish_frame(frames)
        frame = frames[k].sent[-1]
        out_c, out_py = c.on_sensors(frame, None), py.on_sensors(frame, None)
        assert out_c == out_py, tick  # the state's message and any torques sent at once
        # a saturating wrench now and then: the clipped torques and their count too
        setpoint = _setpoint(py, tick, wrench_z=-6.4 if tick % 7 else -900.0)
        torques = c.on_setpoint(setpoint, None)
        assert torques == py.on_setpoint(setpoint, None), tick
        torques = torques or out_c[1]
        assert torques is not None, tick
        plant.torques[:] = 0.0
        plant.torques[k] = Decoder(Kind.TORQUE_COMMAND).decode(torques).body
        plant.step()
    assert c.controller.saturated == py.controller.saturated > 0
    np.testing.assert_array_equal(c.controller.integral, py.controller.integral)
    np.testing.assert_array_equal(c.controller.model.pose, py.controller.model.pose)
    # the safe hold: at the same pose, with the last wrench, in both; the next frame answered with its torques
    assert c.start_hold("test") == py.start_hold("test") is None  # (this tick was answered already)
    np.testing.assert_array_equal(c.hold.wrench, py.hold.wrench)
    plant.publish_frame(frames)
    held = c.on_sensors(frames[k].sent[-1], None)
    assert held == py.on_sensors(frames[k].sent[-1], None) and held[1] is not None


def _frame(robot: RobotProcess, arm: int | None = None) -> bytes:
    body = np.r_[np.full(6, 0.1), np.zeros(6), np.array([0.0, 0.0, 6.4, 0.0, 0.0, 0.0]), 0.0]
    return encode_body(Kind.SENSOR_FRAME, 3, 0.003, robot.index if arm is None else arm, body)


def _refusals(robot: RobotProcess) -> tuple:
    return dict(robot.sensors.refused), robot.sensors.accepted, dict(robot.setpoints.refused), robot.setpoints.accepted


@given(cut=st.one_of(st.just(0), st.integers(-300, 300)), version=st.one_of(st.none(), st.integers(0, 65535)),
       kind=st.one_of(st.none(), st.integers(0, 65535)), field=st.integers(-2, 60),
       bad=st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 5e3]), magic=st.booleans(),
       other_arm=st.booleans(), sequence=st.one_of(st.none(), st.sampled_from([0, 2, 3, 4, 70, 2**63, 2**64 - 1])))
@settings(max_examples=400, deadline=None)
def test_the_c_path_refuses_and_counts_what_the_decoder_does(cut, version, kind, field, bad, magic, other_arm,
                                                             sequence):
    """Each change of a valid frame and setpoint (None, -2: that part kept): the same answer and the same
    counts on both paths, the bounds' and the sequence windows' refusals included. The pair is shared by the
    examples: what is taken (a valid message, a sequence number within the window) moves both alike."""
    c, py = _shared_pair()
    arm = 1 - py.index if other_arm else py.index
    setpoint = np.r_[0.3, 0.0, 0.4, 1.0, 0.0, 0.0, 0.0, np.zeros(18)]
    for message, handle in ((_frame(py, arm), "on_sensors"),
                            (encode_body(Kind.ARM_SETPOINT, 3, 0.003, arm, setpoint), "on_setpoint")):
        wrong = bytearray(message)
        if version is not None:
            struct.pack_into("<H", wrong, 4, version)
        if kind is not None:
            struct.pack_into("<H", wrong, 6, kind)
        if sequence is not None:
            struct.pack_into("<Q", wrong, 8, sequence)
        floats = (len(message) - HEADER.size - 8) // 8
        if field == -1:
            struct.pack_into("<d", wrong, 16, bad)  # the simulated time
        elif 0 <= field < floats:
            struct.pack_into("<d", wrong, HEADER.size + 8 + 8 * field, bad)
        if magic:
            wrong[:4] = b"TNDX"
        wrong = bytes(wrong[:cut] if cut < 0 else wrong + b"\0" * cut)
        assert _outcome(getattr(c, handle), wrong) == _outcome(getattr(py, handle), wrong)
        assert _refusals(c) == _refusals(py)


def _outcome(handle, message: bytes):
    """What a handler gave for `message`, or the message of the ProtocolError it raised."""
    try:
        return handle(message, None)
    except ProtocolError as err:
        return str(err)


@functools.lru_cache(maxsize=1)
def _shared_pair() -> tuple[RobotProcess, RobotProcess]:
    """One pair for every example (hypothesis runs a test many times; a controller takes a second to build)."""
    return _pair()


def test_a_reading_no_sensor_gives_is_refused_on_either_path():
    """Finite readings no arm gives (speeds near the largest float, whose state would overflow): refused as out
    of range by both paths, nothing sent, nothing raised, and the next real frame taken."""
    pair = _pair()
    body = np.r_[np.full(6, 0.1), np.full(6, 1.5e308), np.zeros(7)]
    for robot in pair:
        assert robot.on_sensors(encode_body(Kind.SENSOR_FRAME, 3, 0.003, robot.index, body), None) == (None, None)
        assert robot.tick == -1
        body_ok = np.r_[np.full(6, 0.1), np.zeros(13)]
        state, _ = robot.on_sensors(encode_body(Kind.SENSOR_FRAME, 4, 0.004, robot.index, body_ok), None)
        assert state is not None and robot.tick == 4
    assert _refusals(pair[0]) == _refusals(pair[1]) == ({"range": 1}, 1, {}, 0)
