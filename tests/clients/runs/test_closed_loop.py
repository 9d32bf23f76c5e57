"""Closed-loop runs of the whole system in one process, with sensor noise and model mismatch on.

Shorter paths than the full experiment (the full runs are in the report); the targets are the issue's.
"""

import numpy as np
import pytest

from clients.builders import plant_config_for
from clients.runs.in_process import InProcessCell
from clients.runs.report import summarize
from service.cooperation.clock import Clock
from service.cooperation.task import Limits, Phases, RectanglePath, TaskConfig, WaypointPath, builtin_task


def _run(task, **kw):
    return InProcessCell(task, plant_config_for(task, **kw)).run()


@pytest.fixture(scope="module")
def rectangle_run():
    task = TaskConfig(path=RectanglePath(width=0.06, height=0.04, peak_speed=0.1))
    return _run(task)


def test_short_rectangle_meets_the_position_targets(rectangle_run):
    s = summarize(rectangle_run, None)
    assert rectangle_run.stop_reason is None
    for axis in ("y", "z"):
        assert s["position_error_mm"][axis]["max"] <= 0.5, s["position_error_mm"]
        assert s["position_error_mm"][axis]["rms"] <= 0.1, s["position_error_mm"]
    assert s["qp"]["failures"] == 0 and s["qp"]["fallbacks"] == 0


def test_short_rectangle_internal_force(rectangle_run):
    s = summarize(rectangle_run, None)
    # the issue's target; the joints' friction reversals are the worst moments (docs/experiment.md)
    assert s["internal_force_error_N"]["max"] <= 0.5, s["internal_force_error_N"]
    assert s["internal_force_error_N"]["rms"] <= 0.1, s["internal_force_error_N"]


def test_noise_free_exact_model_tracks_force_and_motion_tightly():
    task = TaskConfig(path=RectanglePath(width=0.04, height=0.03))
    run = _run(task, noise=False, mismatch=False)
    s = summarize(run, None)
    assert s["internal_force_error_N"]["max"] < 0.05
    assert max(s["position_error_mm"][a]["max"] for a in "xyz") < 0.1


def test_wall_pressing_while_sliding():
    base = builtin_task("wall")
    task = base.model_copy(update={"path": WaypointPath(points=[(1.5, 0.04, 0.0), (2.5, 0.0, 0.0)])})
    run = _run(task)
    s = summarize(run, None)
    assert run.stop_reason is None
    assert s["position_error_mm"]["z"] is None  # force-controlled
    assert s["position_error_mm"]["y"]["max"] <= 0.5
    assert s["external_force_error_N"]["max"] <= 1.0, s["external_force_error_N"]
    # the wall really carries the commanded 10 N in the steady window
    steady = np.array(run.log["phase"]) == "move"
    assert np.mean(run.log["env_true"][steady]) == pytest.approx(10.0, abs=0.3)


def test_supervisor_stops_safely_and_holds_the_box():
    task = TaskConfig(path=RectanglePath(width=0.06, height=0.04), limits=Limits(position_error=2e-5))
    run = _run(task)
    assert run.stop_reason is not None and "object position error" in run.stop_reason
    log = run.log
    stopped = log["phase"] == "stopped"
    assert stopped.sum() > 50
    z = log["true_position"][stopped][:, 2]
    assert np.ptp(z) < 5e-4  # held where it was, not dropped
    # the internal force is kept at its value when the stop came
    at_stop = log["squeeze_desired"][np.argmax(stopped)]
    np.testing.assert_allclose(log["squeeze_desired"][stopped], at_stop)
    np.testing.assert_allclose(log["squeeze_true"][stopped][100:], at_stop, atol=0.5)
    assert np.all(np.isfinite(log["torques"]))


def test_setpoints_applied_late_need_the_real_time_gain():
    """Real time applies each setpoint a tick late or more: the default internal-force gain does not survive
    one tick, REALTIME_INTERNAL_KI survives three, and task_for_clock lowers a task's gain to it there."""
    from service.cooperation.task import REALTIME_INTERNAL_KI, task_for_clock

    task = TaskConfig(path=RectanglePath(width=0.06, height=0.04))
    late = InProcessCell(task, plant_config_for(task), setpoint_delay=1).run()
    assert late.stop_reason is not None and "internal force" in late.stop_reason
    tolerant, note = task_for_clock(task, Clock.REALTIME)
    assert tolerant.gains.internal_ki == REALTIME_INTERNAL_KI and "1300 -> 400" in note
    assert task_for_clock(tolerant, Clock.REALTIME) == (tolerant, None)
    assert task_for_clock(task, Clock.LOCKSTEP) == (task, None)
    result = InProcessCell(tolerant, plant_config_for(tolerant), setpoint_delay=3).run()
    assert result.stop_reason is None
    assert summarize(result, None)["internal_force_error_N"]["max"] <= 2.5
    with pytest.raises(ValueError, match="setpoint_delay"):
        InProcessCell(task, plant_config_for(task), setpoint_delay=-1)


def test_a_service_that_skips_ticks_integrates_over_them_and_keeps_tracking():
    """A real-time service misses ticks (it kept 55-97 % of them on this machine). Its next cycle integrates
    the HIC and F_e over the ticks it missed, and the task clock counts them: with one tick in five
    missed the position error stays what it is with none (0.10 mm here). Counting only its own cycles, the
    reference ran slower than the twist it commanded and the box led it by 1.35 mm."""
    task = TaskConfig(path=RectanglePath(width=0.06, height=0.04), phases=Phases(hold=0.2, squeeze=0.3))
    every = summarize(InProcessCell(task, plant_config_for(task)).run(), None)
    result = InProcessCell(task, plant_config_for(task), skip_every=5).run()
    skipping = summarize(result, None)
    assert result.stop_reason is None
    for axis in "yz":
        assert skipping["position_error_mm"][axis]["max"] <= 1.2 * every["position_error_mm"][axis]["max"]
    assert result.cycles == pytest.approx(0.8 * every["cycles"], abs=2)
    with pytest.raises(ValueError, match="skip_every"):
        InProcessCell(task, plant_config_for(task), skip_every=1)


def test_the_internal_force_loop_holds_when_the_service_misses_half_the_ticks_and_setpoints_come_late():
    """The internal-force PI integrates one period per cycle, so its gain per second falls with the service's
    rate. Integrating over the missed ticks instead, this run (one tick in two missed, setpoints two cycles
    late, the real-time gain) passed the 10 N limit at 0.5 s."""
    from service.cooperation.task import task_for_clock

    task, _ = task_for_clock(TaskConfig(path=RectanglePath(width=0.06, height=0.04),
                                        phases=Phases(hold=0.2, squeeze=0.3)), Clock.REALTIME)
    result = InProcessCell(task, plant_config_for(task), setpoint_delay=2, skip_every=2).run()
    assert result.stop_reason is None
    summary = summarize(result, None)
    assert summary["internal_force_error_N"]["max"] <= 4.0
    assert summary["position_error_mm"]["y"]["max"] <= 0.2
