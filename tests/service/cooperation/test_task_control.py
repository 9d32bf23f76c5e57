"""Operator control of a running task: start, pause, resume, stop, and settings changed between cycles."""

import numpy as np
import pytest

from models.cell import Cell, CellConfig
from models.errors import ConfigError
from service.cooperation.clock import Clock
from service.cooperation.states import TaskState
from service.cooperation.supervisor import PAUSE_TIME, TaskClock
from service.cooperation.task import TaskConfig, builtin_task
from service.coordination.coordinator import CoordinationService
from service.coordination.planner import PathPlanner, rectangle_moves, time_scaled
from service.wire.messages import ArmSetpoint, ArmState, StatesOfBodies
from solvers.priority import Priority

PERIOD = 0.001


def test_clock_pauses_smoothly_and_resumes():
    clock = TaskClock(running=True)
    for _ in range(100):
        clock.advance(PERIOD)
    assert clock.time == pytest.approx(0.1)
    clock.set_running(False)
    rates = []
    for _ in range(int(2 * PAUSE_TIME / PERIOD)):
        rates.append(clock.rate())
        clock.advance(PERIOD)
    rate = np.array([r for r, _ in rates])
    slope = np.array([d for _, d in rates])
    assert rate[0] == pytest.approx(1.0) and rate[-1] == 0.0
    assert np.all(np.diff(rate) <= 1e-15), "the rate falls monotonically"
    assert np.max(np.abs(np.diff(rate))) < 2.0 * PERIOD / PAUSE_TIME, "no jump in the rate"
    assert np.allclose(np.gradient(rate, PERIOD)[5:-5], slope[5:-5], atol=1e-2), "rate_dot is the rate's slope"
    # the task time stops about half a ramp's worth after the pause
    stopped = clock.time
    assert stopped == pytest.approx(0.1 + PAUSE_TIME / 2, abs=2 * PERIOD)
    clock.advance(PERIOD)
    assert clock.time == stopped
    clock.set_running(True)
    for _ in range(int(PAUSE_TIME / PERIOD) + 1):
        clock.advance(PERIOD)
    assert clock.rate() == (1.0, 0.0)


def test_time_scaled_reference_is_the_derivative_of_the_scaled_path():
    """With s(t) moving at a ramping rate, the scaled velocity and acceleration are ds/dt and d2s/dt2 of p(s)."""
    planner = PathPlanner(np.zeros(3), rectangle_moves(0.2, 0.15, 0.1, 0.2, 1), np.eye(3), 1.3)
    clock = TaskClock(running=True)
    for _ in range(1500):
        clock.advance(PERIOD)
    clock.set_running(False)
    positions, velocities, accelerations = [], [], []
    for _ in range(400):
        ref = time_scaled(planner.reference(clock.time), *clock.rate(), 1.3)
        positions.append(ref.position)
        velocities.append(ref.velocity)
        accelerations.append(ref.acceleration)
        clock.advance(PERIOD)
    p, v, a = map(np.array, (positions, velocities, accelerations))
    assert np.allclose(np.gradient(p, PERIOD, axis=0)[2:-2], v[2:-2], atol=2e-4)
    assert np.allclose(np.gradient(v, PERIOD, axis=0)[2:-2], a[2:-2], atol=5e-3)


def _service(task=None):
    cell = Cell(CellConfig())
    service = CoordinationService(task or builtin_task("rectangle"), cell.box,
                                  [cell.box_T_grasp(k) for k in range(2)], [3.0, 6.0], PERIOD)
    states = []
    for k in range(2):
        pose = cell.world_T_box_nominal() @ cell.box_T_grasp(k)
        states.append(ArmState(pose, np.zeros(6), np.zeros(6), np.eye(6), -1e3 * np.ones(6), 1e3 * np.ones(6)))
    return service, states


def test_commands_follow_the_task_state():
    service, states = _service()
    service.start(states, running=False)
    assert service.state == TaskState.WAITING
    for _ in range(50):
        service.cycle(states)
    assert service.task_clock.time == 0.0, "waiting, the task clock stands still"
    with pytest.raises(ConfigError, match="cannot pause: the task is waiting"):
        service.command("pause")
    with pytest.raises(ConfigError, match="command must be one of"):
        service.command("jump")
    assert service.command("start") == TaskState.RUNNING
    assert service.command("pause") == TaskState.PAUSED
    with pytest.raises(ConfigError, match="cannot start"):
        service.command("start")
    assert service.command("resume") == TaskState.RUNNING
    assert service.command("stop") == TaskState.STOPPED
    assert service.supervisor.stop_reason.startswith("operator stop")
    with pytest.raises(ConfigError, match="cannot stop: the task is stopped"):
        service.command("stop")


def test_each_setpoint_carries_its_message_body():
    """The cycle graph gives each arm's motion as it travels; with the distributor's wrench that is the
    setpoint's ARM_SETPOINT body (what the robots' graphs read): the numbers converting the setpoint gives."""
    service, states = _service()
    service.start(states, running=True)
    for _ in range(30):
        setpoints, _ = service.cycle(states)
    for setpoint in setpoints:
        converted = ArmSetpoint(setpoint.pose, setpoint.twist, setpoint.acceleration, setpoint.wrench).wire_body()
        np.testing.assert_allclose(setpoint.wire, converted, rtol=0.0, atol=1e-15)


def test_a_cycle_on_message_bodies_is_the_cycle_on_states_and_makes_no_state_on_the_fast_path(monkeypatch):
    """What a service process runs (cycle_bodies: ARM_STATE bodies in, ARM_SETPOINT bodies out) equals the
    in-process cycle, and converts no body to an ArmState while the fast path holds."""
    on_states, states = _service()
    on_bodies, _ = _service()
    on_states.start(states, running=True)
    on_bodies.start(states, running=True)
    bodies = [s.wire_body() for s in states]
    made = []
    real = ArmState.from_wire_body.__func__
    monkeypatch.setattr(ArmState, "from_wire_body", classmethod(lambda cls, body: made.append(1) or real(cls, body)))
    for _ in range(40):
        setpoints, record = on_states.cycle(states)
        sent, record_of_bodies = on_bodies.cycle_bodies(bodies)
        np.testing.assert_array_equal(sent, np.array([sp.wire for sp in setpoints]))
        np.testing.assert_array_equal(record_of_bodies.grasp_command, record.grasp_command)
    assert on_bodies.distributor.counters.fast == 40 and not made


def test_the_records_logged_parts_are_what_they_name():
    """The record's log-only parts are views into one output of the cycle graph (LOGGED): each where its name
    says, against the blocks' numpy twins (the wall task, so that the environment command is not zero)."""
    from service.coordination.synthesizers import synthesize_forces, synthesize_motion

    service, states = _service(builtin_task("wall"))
    service.start(states, running=True)
    for _ in range(150):  # into the squeeze: the environment command ramps up
        service.cycle(states)
    states = [ArmState(s.pose, s.twist + 0.01 * k, s.wrench + np.arange(6) * k, s.torque_map, s.torque_low,
                       s.torque_high) for k, s in enumerate(states, start=1)]
    _, record = service.cycle(states)
    pose, twist = synthesize_motion([s.pose for s in states], service.box_T_grasps, [s.twist for s in states],
                                    service._grasp_T_boxes)
    object_wrench = synthesize_forces(np.array([s.pose[:3, 3] for s in states]), pose[:3, 3],
                                      np.array([s.wrench for s in states]))[0]
    ramp = service.supervisor.ramp(service.elapsed)
    np.testing.assert_array_equal(record.grasp_measured, [s.wrench for s in states])
    np.testing.assert_allclose(record.object_twist, twist, atol=1e-12)
    np.testing.assert_allclose(record.object_position, pose[:3, 3], atol=1e-12)
    np.testing.assert_allclose(record.object_wrench, object_wrench, atol=1e-10)
    assert np.any(record.env_command != 0.0)
    np.testing.assert_allclose(record.env_command, ramp * np.asarray(service.task.env_force), atol=1e-12)
    np.testing.assert_allclose(record.ref_position, service.planner.reference(0.0).position, atol=1e-12)
    np.testing.assert_allclose(record.ref_rotation, service.planner.rotation, atol=1e-12)
    assert np.any(record.env_estimate != record.object_wrench)
    assert record.logged.size == 36 + 6 * len(states)


def test_a_cycle_on_bodies_equals_the_cycle_on_states_through_qps_a_blend_and_a_stop():
    """Off the fast path the service process's cycle reads ArmStates made from the bodies (StatesOfBodies):
    the same setpoints as the in-process cycle through QPs (torque limits that bind), the blend of a change
    of priority, and a stop."""
    on_states, states = _service()
    on_bodies, _ = _service()
    tight = [ArmState(s.pose, s.twist, s.wrench, s.torque_map, -np.full(6, 4.0), np.full(6, 4.0)) for s in states]
    for service in (on_states, on_bodies):
        service.start(tight, running=True)
    blended = 0
    for k in range(120):
        for service in (on_states, on_bodies):
            if k == 20:
                service.change_settings({"priority": Priority.INTERNAL_FIRST})
            if k == 60:
                service.command("stop")
        setpoints, record = on_states.cycle(tight)
        sent, record_of_bodies = on_bodies.cycle_bodies([s.wire_body() for s in tight])
        blended += on_bodies._blend_from is not None
        np.testing.assert_allclose(sent, np.array([sp.wire for sp in setpoints]), rtol=0.0, atol=1e-12)
        assert record_of_bodies.qp_status == record.qp_status and record_of_bodies.priority == record.priority
    solved = on_bodies.distributor.counters
    assert solved.solves - solved.fast > 0 and on_bodies.supervisor.stop_reason is not None
    assert blended > 10 and record.priority == Priority.INTERNAL_FIRST


def test_states_of_bodies_are_made_when_first_read():
    _, states = _service()
    lazy = StatesOfBodies([s.wire_body() for s in states])
    assert len(lazy) == len(states) and lazy._states == [None] * len(states)
    np.testing.assert_allclose(lazy[1].pose, states[1].pose, rtol=0.0, atol=1e-15)
    assert lazy._states[0] is None and lazy[1] is lazy[1]
    assert [s.torque_map.shape for s in lazy] == [(6, 6)] * len(states) and len(lazy[:1]) == 1


def test_settings_change_is_validated_and_all_or_nothing():
    service, states = _service()
    service.start(states)
    before = service.settings()
    with pytest.raises(ConfigError, match=r"settings: gains.internal_ki: .*less than or equal to 1500"):
        service.change_settings({"priority": "weighted", "gains": {"internal_ki": 5000.0}})
    assert service.settings() == before and service.task.priority == Priority.HIC_FIRST, "nothing half-applied"
    with pytest.raises(ConfigError, match="gains.kp cannot change while the task runs"):
        service.change_settings({"gains": {"kp": 10.0}})
    with pytest.raises(ConfigError, match="grasp cannot change"):
        service.change_settings({"grasp": "frictional"})
    after = service.change_settings({"priority": "weighted", "gains": {"internal_ki": 400.0}})
    assert after["priority"] == "weighted" and after["gains"]["internal_ki"] == 400.0
    assert service.internal.ki == 400.0 and service.priority == Priority.WEIGHTED
    assert service._blend_from == Priority.HIC_FIRST, "a priority change blends the commanded wrenches"


def test_a_real_time_service_keeps_the_internal_gain_late_setpoints_tolerate():
    from service.cooperation.task import REALTIME_INTERNAL_KI
    from service.network.node import ServeConfig, ServiceProcess

    proc = ServiceProcess(ServeConfig(task=TaskConfig(), clock=Clock.REALTIME))
    assert proc.service.task.gains.internal_ki == REALTIME_INTERNAL_KI  # lowered from the task's 1300
    assert any("1300 -> 400" in event for event in proc.events)
    before = proc.service.settings()
    with pytest.raises(ConfigError, match=r"internal_ki must be at most 400 /s on the realtime clock.*got 1300"):
        proc.change_settings({"priority": "weighted", "gains": {"internal_ki": 1300.0}})
    assert proc.service.settings() == before, "nothing half-applied"
    after = proc.change_settings({"gains": {"internal_ki": 300.0}})
    assert after["gains"]["internal_ki"] == 300.0 and proc.events[-1].startswith("settings changed")
    lockstep = ServiceProcess(ServeConfig(task=TaskConfig()))
    assert lockstep.service.task.gains.internal_ki == 1300.0
    assert lockstep.change_settings({"gains": {"internal_ki": 1300.0}})["gains"]["internal_ki"] == 1300.0


def test_a_cycle_after_skipped_ticks_integrates_over_them():
    """cycle(states, ticks): the task clock counts every tick, the HIC's expected twist grows over all of them
    (the same acceleration, so three times the change of one tick), the PI's integral by one period a cycle,
    and beyond section 4's bound (max_cycle_ticks) the ticks are counted as lost instead of integrated."""
    changes = {}
    task = builtin_task("rectangle").model_copy(update={"estimator": "eq5"})  # its first F_e does not depend on dt
    for ticks in (1, 3):
        service, states = _service(task)
        service.start(states)
        moved = []
        for k, s in enumerate(states):
            pose = s.pose.copy()
            pose[:3, 3] += [0.0, 1e-3, -2e-3]  # off the reference: the HIC accelerates
            squeeze = (1 - 2 * k) * np.r_[3.0, 2.0, 1.0, 0.0, 0.0, 0.0]  # opposed: an internal force the PI integrates
            moved.append(ArmState(pose, s.twist, squeeze, s.torque_map, s.torque_low, s.torque_high))
        service.cycle(moved, ticks)
        assert service.task_clock.time == pytest.approx(ticks * PERIOD, rel=1e-12)
        changes[ticks] = (service.hic.twist_s.copy(), service.internal.integral.copy())
    (twist_1, integral_1), (twist_3, integral_3) = changes[1], changes[3]
    assert np.linalg.norm(twist_1) > 1e-6 and np.linalg.norm(integral_1) > 1e-6
    np.testing.assert_allclose(twist_3, 3.0 * twist_1, rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(integral_3, integral_1)

    service, states = _service(builtin_task("rectangle").model_copy(update={"estimator": "eq6"}))
    service.start(states)
    assert service.max_cycle_ticks == 5  # the default impedance (omega_n 30 rad/s, xi 1) at T = 1 ms
    service.cycle(states, service.max_cycle_ticks + 4)
    assert service.lost_ticks == 4
    assert service.task_clock.time == pytest.approx(service.max_cycle_ticks * PERIOD, rel=1e-12)
    # the states moved over all nine ticks: eq. (6) keeps that spacing, not the HIC's capped one
    assert service.estimator.state[13] == pytest.approx((service.max_cycle_ticks + 4) * PERIOD, rel=1e-12)
    service.cycle(states, np.int64(2))  # a numpy integer is a whole number too
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match="ticks must be a whole number"):
            service.cycle(states, bad)
