"""The service process's bookkeeping between messages (no network): which tick it cycles on."""

import numpy as np
import pytest

from models.cell import Cell
from service.cooperation.clock import Clock
from service.network.node import ServeConfig, ServiceProcess
from service.network.transport import MemoryPublisher
from service.wire.messages import ArmState
from service.wire.protocol import Decoder, Kind, encode_body


def _state_message(cell: Cell, arm: int, tick: int) -> bytes:
    pose = cell.world_T_box_nominal() @ cell.box_T_grasp(arm)
    limits = cell.specs[arm].torque_limits
    state = ArmState(pose, np.zeros(6), np.zeros(6), np.eye(6), -limits, limits)
    return encode_body(Kind.ARM_STATE, tick, tick * 0.001, arm, state.wire_body())


def test_the_service_cycles_on_the_newest_tick_every_arm_has_never_on_a_mix(rectangle_task, rectangle_cell):
    """In real time one arm's state can come before the other's. A cycle on arm 0's tick 2 and arm 1's tick 1
    would synthesize the object from grasps a tick apart (at 0.1 m/s, 0.1 mm: eq. (6) read 100 N of it)."""
    proc = ServiceProcess(ServeConfig(task=rectangle_task, autostart=True, clock=Clock.REALTIME))
    cell = rectangle_cell
    publishers = [MemoryPublisher(), MemoryPublisher()]
    sequences = Decoder(Kind.ARM_SETPOINT)

    def feed(arm, *ticks):
        for tick in ticks:
            proc.on_state(arm, _state_message(cell, arm, tick), None)

    feed(0, 0, 1, 2)
    assert not proc.ready(), "arm 1 has not reported"
    feed(1, 0, 1)
    assert proc.ready()
    proc.cycle(publishers)
    assert proc.last_tick == 1 and [sequences.decode(p.sent[-1]).sequence for p in publishers] == [1, 1]
    assert not proc.ready(), "tick 2 is arm 0's only"
    feed(1, 2)
    assert proc.ready()
    proc.cycle(publishers)
    assert proc.last_tick == 2
    feed(0, 3, 4, 5)
    feed(1, 5)
    assert proc.ready()
    before = proc.service.task_clock.time
    proc.cycle(publishers)
    assert proc.last_tick == 5 and proc.cycles == 3
    assert proc.service.task_clock.time - before == pytest.approx(0.003, abs=1e-12), "the task clock counts 3 ticks"
    feed(0, 4)  # older than the last cycle: dropped
    feed(1, 4)
    assert not proc.ready()


def test_a_lost_arm_stands_in_with_its_last_state_and_stops_the_task(rectangle_task, rectangle_cell):
    """An arm lost before the first cycle: its last state stands in and the task stops as it starts (it used
    to start and run with nothing stopping it); lost before it ever reported, or every arm lost: no cycle."""
    task, cell = rectangle_task, rectangle_cell
    proc = ServiceProcess(ServeConfig(task=task, autostart=True))
    proc.on_state(1, _state_message(cell, 1, 0), None)
    proc.lose(1)
    proc.on_state(0, _state_message(cell, 0, 0), None)
    proc.on_state(0, _state_message(cell, 0, 1), None)
    for tick in (0, 1):  # lockstep: every tick in order
        assert proc.ready()
        proc.cycle([MemoryPublisher(), MemoryPublisher()])
        assert proc.last_tick == tick
    assert proc.service.supervisor.stop_reason.startswith(f"lost the {proc.arms[1]} robot controller")
    with pytest.raises(RuntimeError, match="needs ready"):
        proc.cycle([MemoryPublisher(), MemoryPublisher()])

    never = ServiceProcess(ServeConfig(task=task, autostart=True))
    never.lose(1)
    never.on_state(0, _state_message(cell, 0, 0), None)
    assert not never.ready(), "no state of the lost arm to stand in"
    never.lose(0)
    assert not never.ready()


@pytest.mark.parametrize("clock", [Clock.LOCKSTEP, Clock.PIPELINED])
def test_with_the_plant_as_clock_the_service_cycles_on_every_tick_in_order(clock, rectangle_task, rectangle_cell):
    """Pipelined, tick k + 1's states can come before tick k's cycle (the robots' torques of tick k + 1 apply
    the setpoint of tick k): taking the newest tick would skip tick k, whose setpoint the robots wait for."""
    cell = rectangle_cell
    proc = ServiceProcess(ServeConfig(task=rectangle_task, autostart=True, clock=clock))
    publishers = [MemoryPublisher(), MemoryPublisher()]
    sequences = Decoder(Kind.ARM_SETPOINT)
    for arm in (0, 1):
        for tick in (0, 1):
            proc.on_state(arm, _state_message(cell, arm, tick), None)
    for tick in (0, 1):
        assert proc.ready()
        proc.cycle(publishers)
        assert proc.last_tick == tick and [sequences.decode(p.sent[-1]).sequence for p in publishers] == [tick, tick]
    assert not proc.ready() and proc.cycles == 2


def test_the_record_holds_every_cycle_as_it_was(tmp_path, rectangle_task, rectangle_cell):
    """The rows the service writes as it goes read back as the cycles' records, field for field, and
    service.json is the final report."""
    import json

    from service.coordination.coordinator import CycleRecord
    from service.recording.row_file import read_rows

    proc = ServiceProcess(ServeConfig(task=rectangle_task, autostart=True, record=tmp_path))
    publishers = [MemoryPublisher(), MemoryPublisher()]
    seen = []
    for tick in range(300):
        for arm in (0, 1):
            proc.on_state(arm, _state_message(rectangle_cell, arm, tick), None)
        assert proc.ready()
        proc.cycle(publishers)
        seen.append({k: np.array(v) for k, v in proc.last_record.columns().items()})
        proc.keep_record()
    proc.close_record()
    record = read_rows(tmp_path / "service.mcap")
    assert record.complete and record.rows == 300 and list(record.columns["tick"]) == list(range(300))
    log = CycleRecord.log_from_rows(record.columns)
    assert set(log) == set(seen[0])
    for name in log:
        np.testing.assert_array_equal(log[name], np.array([row[name] for row in seen]), err_msg=name)
    report = json.loads((tmp_path / "service.json").read_text())
    assert report["final"] is True and report["cycles"] == 300


def _started(task, cell, clock=Clock.LOCKSTEP) -> ServiceProcess:
    proc = ServiceProcess(ServeConfig(task=task, autostart=True, clock=clock))
    for arm in (0, 1):
        proc.on_state(arm, _state_message(cell, arm, 0), None)
    assert proc.ready()
    proc.cycle([MemoryPublisher(), MemoryPublisher()])
    return proc


def test_a_lost_plant_stops_the_task_and_says_so(rectangle_task, rectangle_cell):
    proc = _started(rectangle_task, rectangle_cell)
    proc.lose_plant()
    assert proc.service.supervisor.stop_reason.startswith("lost the plant")
    assert any("lost the plant" in e for e in proc.status()["events"])


def test_in_real_time_an_arm_whose_states_stop_is_lost(rectangle_task, rectangle_cell):
    """Real time: the UP6's states stop while the SV3X's come: lost once 20 periods of wall time have passed,
    not before; the task stops safely."""
    from service.network.node import WATCHDOG_GRACE, WATCHDOG_TICKS

    proc = _started(rectangle_task, rectangle_cell, Clock.REALTIME)
    now = proc.state_at[0]
    proc.state_at[0] = now + 2 * WATCHDOG_TICKS * 1e-3
    proc.watch(now + 2 * WATCHDOG_TICKS * 1e-3)
    assert not proc.lost, "within the start's grace a late arm is a slow start"
    proc.state_at[0] = now
    proc.first_cycled_at -= WATCHDOG_GRACE
    proc.state_at[0] = now + 0.5 * WATCHDOG_TICKS * 1e-3  # the SV3X still talking
    proc.watch(now + 0.5 * WATCHDOG_TICKS * 1e-3)
    assert not proc.lost
    proc.state_at[0] = now + 2 * WATCHDOG_TICKS * 1e-3
    proc.watch(now + 2 * WATCHDOG_TICKS * 1e-3)
    assert proc.lost == {1}
    assert "lost the up6 arm's states" in proc.service.supervisor.stop_reason
    lockstep = _started(rectangle_task, rectangle_cell)
    lockstep.state_at[0] += 10.0
    lockstep.watch(lockstep.state_at[0])
    assert not lockstep.lost, "with the plant as clock a silent arm stops the cell's time, not the task"


def test_in_real_time_states_that_share_no_tick_stop_the_task_and_say_why(rectangle_task, rectangle_cell):
    """Both arms talk, but the UP6's states lag the SV3X's by more than the service keeps: no tick is common,
    nothing can be cycled on. After 20 periods of that the task stops, saying how far apart they are (it used
    to report running while frozen)."""
    from service.network.node import WATCHDOG_GRACE, WATCHDOG_TICKS

    task, cell = rectangle_task, rectangle_cell
    proc = _started(task, cell, Clock.REALTIME)
    proc.first_cycled_at -= WATCHDOG_GRACE
    for tick in range(1, 140):  # the service keeps the newest 64 of them: 76-139
        proc.on_state(0, _state_message(cell, 0, tick), None)
    for tick in range(1, 30):
        proc.on_state(1, _state_message(cell, 1, tick), None)
    assert not proc.ready() and proc.status()["state_lag_ticks"] == 139 - 29
    now = proc.cycled_at + 2 * WATCHDOG_TICKS * 1e-3
    proc.state_at = [now, now]
    proc.watch(now)
    assert "ticks apart" in proc.service.supervisor.stop_reason
    assert any("no tick every arm has" in e for e in proc.status()["events"])
