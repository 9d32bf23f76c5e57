"""Each process of a cell killed (SIGKILL) or stalled (SIGSTOP for 0.5 s) in the move, on each deterministic
clock: the loss noticed and answered by rule, the box kept (slip <= 1 mm, squeeze within 20 %), and every
process's record readable, the killed one's up to its last second."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest

from clients.runs.distributed import DistributedCell
from clients.runs.records import merge_records
from service.cooperation.clock import Clock
from service.recording.row_file import read_rows
from tests.clients.runs.test_distributed import wait_for_the_move
from tests.clients.runs.test_faults import LAPS, true_squeeze_and_slip

pytestmark = pytest.mark.multiprocess

STALL_S = 0.5
"""[s] of a SIGSTOP."""


RT_PRIORITY = 20
"""SCHED_FIFO priority of the plant and the controllers in the real-time rows (without it a clean real-time run
on two cores stops itself by rule within seconds)."""


def _fault(tmp_path, clock: Clock, role: str, fault: str) -> dict:
    """Run LAPS on `clock`, hit `role` with `fault` a second into the move, let the cell go on for 2 s, stop it;
    the processes' reports (as they last wrote them) and the exit codes."""
    hold = ["--hold-after", "0.3"]
    cell = DistributedCell(LAPS, tmp_path, cell=f"{fault}{clock.value[0]}{role[0]}", clock=clock,
                           extra={"robot/sv3x": hold, "robot/up6": hold},
                           rt_priority=RT_PRIORITY if clock == Clock.REALTIME else None)
    try:
        cell.start()
        with cell.session() as session:
            wait_for_the_move(session, cell)
            process = cell.children[role].process
            if fault == "kill":
                process.send_signal(signal.SIGKILL)
                process.wait(timeout=10)
            else:
                process.send_signal(signal.SIGSTOP)
                time.sleep(STALL_S)
                process.send_signal(signal.SIGCONT)
            time.sleep(2.0)
    finally:
        codes = cell.stop()
    reports = {name: json.loads((tmp_path / f"{name}.json").read_text())
               for name in ("service", "plant", "robot-sv3x", "robot-up6")}
    return {"codes": codes, **reports}


def _box_kept(tmp_path, since: int, until_tokens_go: bool = False) -> tuple[float, float, float]:
    """From tick `since` to the launcher's stop (the drives taking the arms, or, until_tokens_go, only those
    taken as their tokens went): the true squeeze's least and most [N] and the box's largest slip in the
    UP6's claw [m]."""
    ticks, squeeze, in_claw = true_squeeze_and_slip(tmp_path, arm=1)
    plant = json.loads((tmp_path / "plant.json").read_text())
    stopped = [b["tick"] for b in plant["braked"].values()
               if b["tick"] > since + 100 and (not until_tokens_go or "token" in b["reason"])]
    window = (ticks >= since) & (ticks < (min(stopped) if stopped else ticks[-1] + 1))
    assert window.sum() > 500, "the cell did not go on after the fault"
    slip = np.linalg.norm(in_claw[window] - in_claw[window][0], axis=1).max()
    return float(squeeze[window].min()), float(squeeze[window].max()), float(slip)


def _assert_box_kept(tmp_path, since: int, band: float = 0.2, until_tokens_go: bool = False) -> None:
    low, high, slip = _box_kept(tmp_path, since, until_tokens_go)
    target = LAPS.internal_force
    assert slip <= 1e-3, f"the box slipped {slip * 1e3:.2f} mm"
    assert max(target - low, high - target) <= band * target, (low, high)


CLOCKS = [Clock.LOCKSTEP, Clock.PIPELINED]
"""(tests/clients/runs/test_faults.py kills a robot controller and the service on the pipelined clock.)"""


def test_a_killed_robot_controller_in_lockstep(tmp_path):
    """As on the pipelined clock (test_faults.py), and within the same 20 %."""
    clock = Clock.LOCKSTEP
    run = _fault(tmp_path, clock, "robot/up6", "kill")
    assert run["codes"]["robot/up6"] == -signal.SIGKILL
    braked, sv3x = run["plant"]["braked"]["up6"], run["robot-sv3x"]
    assert "token" in braked["reason"] and braked["tick"] - run["plant"]["torques_tick"]["up6"] <= 20
    assert sv3x["hold_reason"].startswith(("the robot/up6 process is gone", "the plant's drives hold the up6"))
    assert sv3x["hold_tick"] - braked["tick"] <= 20
    assert run["service"]["stop_reason"].startswith("lost the up6 robot controller")
    assert run["robot-up6"]["final"] is False and braked["tick"] - run["robot-up6"]["tick"] <= 1.5 * _rate(run)
    _assert_box_kept(tmp_path, braked["tick"])


def test_a_killed_service_in_lockstep(tmp_path):
    run = _fault(tmp_path, Clock.LOCKSTEP, "service", "kill")
    holds = [run[f"robot-{a}"] for a in ("sv3x", "up6")]
    assert any(h["hold_reason"].startswith("the service process is gone") for h in holds), holds
    assert max(h["hold_tick"] for h in holds) - min(h["hold_tick"] for h in holds) <= 20, holds
    rows = read_rows(tmp_path / "service.mcap")
    held_at = min(h["hold_tick"] for h in holds)
    assert not rows.complete and held_at - rows.columns["tick"][-1] <= 1.5 * _rate(run)
    assert any(line.startswith("service: its rows end") for line in merge_records(tmp_path, LAPS).missing)
    _assert_box_kept(tmp_path, held_at)


@pytest.mark.parametrize("clock", CLOCKS)
def test_a_killed_plant(tmp_path, clock):
    run = _fault(tmp_path, clock, "plant", "kill")
    assert run["service"]["stop_reason"].startswith("lost the plant")
    assert all(code == 0 for role, code in run["codes"].items() if role != "plant"), run["codes"]
    rows = read_rows(tmp_path / "plant.mcap")
    cycled = read_rows(tmp_path / "service.mcap").columns["tick"][-1]
    assert not rows.complete and cycled - rows.columns["tick"][-1] <= 1.5 * _rate(run)


@pytest.mark.parametrize("clock", CLOCKS)
@pytest.mark.parametrize("role", ["plant", "robot/up6"])
def test_a_stalled_plant_or_robot_controller_pauses_the_cell_or_stops_it_by_rule(tmp_path, clock, role):
    """On a deterministic clock the others wait for the stalled process (within the plant's 2 s deadline): the
    cell pauses and goes on as before; or, if a robot controller waited for its setpoint longer than its
    --hold-after (0.3 s here), it holds by that rule and the service stops the task for it. Either way the box
    is kept and every process ends cleanly."""
    run = _fault(tmp_path, clock, role, "stop")
    assert run["codes"] == {"service": 0, "robot/sv3x": 0, "robot/up6": 0, "plant": 0}
    assert run["plant"]["misses"] == {"sv3x": 0, "up6": 0}
    last_cycle = read_rows(tmp_path / "service.mcap").columns["tick"][-1]  # the launcher's stop
    held = {arm: run[f"robot-{arm}"] for arm in ("sv3x", "up6")
            if run[f"robot-{arm}"]["hold_tick"] is not None and run[f"robot-{arm}"]["hold_tick"] < last_cycle}
    reason = run["service"]["stop_reason"]
    if held:
        assert any(r["hold_reason"].startswith("no setpoint for 0.3 s") for r in held.values()), held
        assert len(held) == 2, "one arm held, the other not"
        assert "in its safe hold" in reason, reason
    else:
        assert reason.startswith("service stopped"), reason
    _assert_box_kept(tmp_path, min([r["hold_tick"] for r in held.values()], default=1000))


def _may_run_real_time() -> bool:
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
        os.sched_setscheduler(0, old[0], old[1])
        return True
    except (OSError, AttributeError):
        return False


real_time = pytest.mark.skipif(not _may_run_real_time(), reason="SCHED_FIFO refused: --rt-priority needs it")


@real_time
def test_a_killed_robot_controller_in_real_time(tmp_path):
    """The plant's drives hold the lost arm on its token's loss or on 20 ticks without its torques, whichever
    the wall clock brings first."""
    run = _fault(tmp_path, Clock.REALTIME, "robot/up6", "kill")
    braked, sv3x = run["plant"]["braked"]["up6"], run["robot-sv3x"]
    assert braked["tick"] - run["plant"]["torques_tick"]["up6"] <= 20, braked
    assert sv3x["hold_reason"].startswith(("the robot/up6 process is gone", "the plant's drives hold the up6"))
    assert abs(sv3x["hold_tick"] - braked["tick"]) <= 20
    assert run["service"]["stop_reason"].startswith("lost the up6")
    _assert_box_kept(tmp_path, braked["tick"])


@real_time
def test_a_killed_service_in_real_time(tmp_path):
    run = _fault(tmp_path, Clock.REALTIME, "service", "kill")
    holds = [run[f"robot-{a}"] for a in ("sv3x", "up6")]
    assert any(h["hold_reason"].startswith("the service process is gone") for h in holds), holds
    assert max(h["hold_tick"] for h in holds) - min(h["hold_tick"] for h in holds) <= 20, holds
    _assert_box_kept(tmp_path, min(h["hold_tick"] for h in holds))


@real_time
def test_a_killed_plant_in_real_time(tmp_path):
    run = _fault(tmp_path, Clock.REALTIME, "plant", "kill")
    assert run["service"]["stop_reason"].startswith("lost the plant")
    assert all(code == 0 for role, code in run["codes"].items() if role != "plant"), run["codes"]


@real_time
def test_a_stalled_service_in_real_time_holds_the_arms_within_50_ticks(tmp_path):
    """The robots answer each frame with the newest setpoint; once it is STALE_SETPOINT_TICKS old they hold
    (the later one may learn of the other's hold first, from its held token, a tick before its own newest
    setpoint is that old), and the service, resumed, stops the task by rule."""
    from clients.robot.node import STALE_SETPOINT_TICKS

    run = _fault(tmp_path, Clock.REALTIME, "service", "stop")
    assert run["codes"] == {"service": 0, "robot/sv3x": 0, "robot/up6": 0, "plant": 0}
    holds = [run[f"robot-{a}"] for a in ("sv3x", "up6")]
    reasons = [(h["hold_reason"], h["hold_tick"]) for h in holds]
    stale = [r.startswith(f"no setpoint for {STALE_SETPOINT_TICKS} ticks") for r, _ in reasons]
    told = [r.startswith("the robot/") and r.endswith("is in its safe hold") for r, _ in reasons]
    assert any(stale) and all(a or b for a, b in zip(stale, told)), (reasons, run["plant"]["braked"])
    assert max(t for _, t in reasons) - min(t for _, t in reasons) <= 5, reasons
    assert run["service"]["state"] in ("stopped", "done") and run["service"]["stop_reason"], run["service"]
    _assert_box_kept(tmp_path, min(h["hold_tick"] for h in holds))


@real_time
def test_a_stalled_robot_controller_in_real_time_is_held_by_the_drives_and_the_other_arm_alone(tmp_path):
    """The stalled arm's drives take it after 20 ticks and the other arm holds alone (on the plant's held
    token, or on its stale-setpoint rule, whichever comes first); resumed, the stalled
    controller drops the frames that waited (all of them: every real-time frame is stamped) instead of
    answering them on a core the other arm needs. Should the other arm's torques still come late past their
    limit, its drives hold it too, and the two drive holds keep the squeeze until the launcher stops the
    cell."""
    run = _fault(tmp_path, Clock.REALTIME, "robot/up6", "stop")
    assert run["codes"] == {"service": 0, "robot/sv3x": 0, "robot/up6": 0, "plant": 0}
    braked = run["plant"]["braked"]
    assert braked["up6"]["reason"] == "no torques for 20 ticks", braked
    # the other arm holds alone on the plant's word, or, should that come later than 50 ticks, on its own
    # stale-setpoint rule (the service, without the UP6's states, sends it none)
    assert run["robot-sv3x"]["hold_reason"].startswith(("the plant's drives hold the up6",
                                                        "no setpoint for 50 ticks")), run["robot-sv3x"]
    assert run["robot-up6"]["stale_frames"] >= 0.8 * STALL_S * _rate(run), run["robot-up6"]
    _assert_box_kept(tmp_path, braked["up6"]["tick"], until_tokens_go=True)


@real_time
def test_a_stalled_plant_in_real_time_is_held_by_rule(tmp_path):
    run = _fault(tmp_path, Clock.REALTIME, "plant", "stop")
    assert run["codes"] == {"service": 0, "robot/sv3x": 0, "robot/up6": 0, "plant": 0}
    holds = [run[f"robot-{a}"] for a in ("sv3x", "up6")]
    assert all(h["safe_hold"] for h in holds), holds
    assert run["service"]["stop_reason"], run["service"]
    _assert_box_kept(tmp_path, min(h["hold_tick"] for h in holds))


def _rate(run: dict) -> float:
    """[ticks/s] the cell ran at, as its processes last reported (a killed one's report may be older)."""
    return max(run[name]["loop"]["cycles_per_s"] for name in ("plant", "robot-sv3x", "robot-up6"))
