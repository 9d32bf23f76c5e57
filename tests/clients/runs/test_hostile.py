"""The hostile set against the processes' own receivers, with no network: none applied, every one counted.

The plant, both robot controllers and the service run a lockstep loop through their message handlers (as
clients/bench/loop.node_work does); hostile messages are delivered at every stage of every tick. The loop's
torques and setpoints must be those of the clean loop, bit for bit.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clients.checks.hostile import ARM_CATEGORIES, OLD_BY, STATUS_CATEGORIES, HostileSet
from clients.plant.node import PlantNodeConfig, PlantProcess
from clients.robot.node import RobotNodeConfig, RobotProcess
from clients.runs.distributed import StatusReader
from models.cell import Cell, CellConfig
from service.network.node import ServeConfig, ServiceProcess
from service.network.transport import MemoryPublisher
from service.wire.protocol import Kind
from tests.clients.runs.test_distributed import SHORT

TICKS = 260
HOSTILE_FROM = OLD_BY + 20
"""The hostile messages begin once the cell is past this tick (old sequence numbers exist)."""


class Loop:
    """Plant, robots and service of SHORT in one process, in lockstep through their handlers."""

    def __init__(self):
        self.plant = PlantProcess(PlantNodeConfig(task=SHORT))
        self.robots = [RobotProcess(RobotNodeConfig(task=SHORT, arm=a)) for a in self.plant.arms]
        self.service = ServiceProcess(ServeConfig(task=SHORT, autostart=True))
        self.status = StatusReader()
        self.frames = [MemoryPublisher() for _ in self.robots]
        self.setpoints = [MemoryPublisher() for _ in self.robots]
        self.captured: dict[str, list[bytes]] = {}
        self.status_sequence = 0

    def deliver(self, stream, payload: bytes) -> None:
        """A hostile message to its key's receiver, which must take nothing of it."""
        k = stream.arm
        if stream.kind == Kind.SENSOR_FRAME:
            assert self.robots[k].on_sensors(payload, None) == (None, None)
        elif stream.kind == Kind.ARM_SETPOINT:
            assert self.robots[k].on_setpoint(payload, None) is None, (stream, self.robots[k].tick)
        elif stream.kind == Kind.TORQUE_COMMAND:
            self.plant.on_torques(k, payload, None)
        elif stream.kind == Kind.ARM_STATE:
            self.service.on_state(k, payload, None)
        else:
            assert self.status.read(payload) is None

    def refused(self) -> int:
        counts = [[s.decoder for s in self.plant.streams], [r.sensors for r in self.robots],
                  [r.setpoints for r in self.robots], [s.decoder for s in self.service.streams], [self.status.decoder]]
        return sum(sum(d.refused.values()) for group in counts for d in group)

    def run(self, hostile: HostileSet | None = None, per_stage: int = 0) -> tuple[list, list, Counter]:
        """The torques applied and the setpoints sent each tick, and the hostile categories delivered."""
        plant, robots, service = self.plant, self.robots, self.service
        torques_applied, setpoints_sent, delivered = [], [], Counter()

        def attack():
            if hostile is None or plant.frame.tick < HOSTILE_FROM:
                return
            for stream, payload, category in hostile.messages(per_stage, plant.frame.tick, self.status_sequence,
                                                              self.captured):
                try:
                    self.deliver(stream, payload)
                except AssertionError as err:
                    raise AssertionError(f"{category}: {err}") from None
                delivered[category] += 1

        def capture(key, message):
            self.captured.setdefault(key, []).append(message)

        streams = {(s.kind, s.arm): s.key for s in (hostile.streams if hostile else ())}
        for _ in range(TICKS):
            plant.publish_frame(self.frames)
            attack()
            states = []
            for k, robot in enumerate(robots):
                frame = self.frames[k].sent.pop()
                capture(streams.get((Kind.SENSOR_FRAME, k)), frame)
                state, _ = robot.on_sensors(frame, None)
                states.append(state)
            attack()
            for k, state in enumerate(states):
                capture(streams.get((Kind.ARM_STATE, k)), state)
                service.on_state(k, state, None)
            assert service.ready()
            service.cycle(self.setpoints)
            message = service.status_message()
            self.status_sequence += 1
            assert self.status.read(message) is not None
            attack()
            torques = []
            for k, robot in enumerate(robots):
                setpoint = self.setpoints[k].sent.pop()
                capture(streams.get((Kind.ARM_SETPOINT, k)), setpoint)
                setpoints_sent.append(setpoint)
                torques.append(robot.on_setpoint(setpoint, None))
            attack()
            for k, message in enumerate(torques):
                capture(streams.get((Kind.TORQUE_COMMAND, k)), message)
                plant.on_torques(k, message, None)
            assert plant.complete()
            torques_applied.append(plant.torques.copy())
            plant.step()
        return torques_applied, setpoints_sent, delivered


@pytest.fixture(scope="module")
def attacked() -> tuple[Loop, Counter, int]:
    """A loop run under attack beside a clean one: (the attacked loop, categories delivered, refusals)."""
    clean = Loop()
    clean_torques, clean_setpoints, _ = clean.run()
    assert clean.refused() == 0
    loop = Loop()
    torques, setpoints, delivered = loop.run(HostileSet(Cell(CellConfig()), seed=7), per_stage=6)
    assert setpoints == clean_setpoints
    np.testing.assert_array_equal(np.array(torques), np.array(clean_torques))
    return loop, delivered, loop.refused()


def test_no_hostile_message_is_applied_and_every_one_is_counted(attacked):
    loop, delivered, refused = attacked
    assert refused == sum(delivered.values()) > 3000
    assert set(delivered) == set(ARM_CATEGORIES) | set(STATUS_CATEGORIES)


@given(seed=st.integers(0, 2**32 - 1), count=st.integers(1, 40))
@settings(max_examples=60, deadline=None)
def test_any_hostile_set_is_refused_by_a_running_cells_receivers(attacked, seed, count):
    """Receivers that refuse a message are unchanged by it, so the attacked loop's, at its last tick, serve
    every example: each message refused and counted once."""
    loop = attacked[0]
    before = loop.refused()
    hostile = HostileSet(Cell(CellConfig()), seed=seed)
    for stream, payload, _ in hostile.messages(count, loop.plant.frame.tick, loop.status_sequence, loop.captured):
        loop.deliver(stream, payload)
    assert loop.refused() == before + count


def test_a_status_reader_that_joins_late_takes_the_status():
    """The status counter runs on five times a second from the service's start: a launcher that subscribes
    after a slow start sees a high first number and must take it (with a window of 64 it refused every status,
    and waited for a `done` it had been sent)."""
    from clients.runs.distributed import STATUS_AHEAD
    from service.cooperation.states import Phase, TaskState
    from service.wire.protocol import encode
    from solvers.priority import Priority

    def status(sequence: int) -> bytes:
        return encode(Kind.STATUS, sequence, 1.0, phase=Phase.DONE, priority=Priority.HIC_FIRST,
                      state=TaskState.DONE, solves=1, failures=0, fallbacks=0, position_error=0.0,
                      orientation_error=0.0, internal_force_error=0.0)

    reader = StatusReader()
    assert reader.read(status(500)) is not None
    assert reader.read(status(501)) is not None
    assert reader.read(status(400)) is None and reader.decoder.refused["old"] == 1
    assert reader.read(status(501 + STATUS_AHEAD + 1)) is None and reader.decoder.refused["ahead"] == 1
