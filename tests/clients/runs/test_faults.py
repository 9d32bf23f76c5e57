"""A process of the cell killed in the middle of the task, on real processes: detected within 20 ticks, the
box never dropped (its true slip in a claw <= 1 mm) and the true squeeze within 20 % of its target from then
on."""

from __future__ import annotations

import json
import os
import signal
import time
from contextlib import contextmanager

import numpy as np
import pytest

from clients.robot.arm_model import cell_arm_models
from clients.runs.distributed import DistributedCell
from clients.runs.records import merge_records, plant_truth
from models.cell import Cell, CellConfig
from models.grasp import internal_map, squeeze_directions
from service.cooperation.clock import Clock
from service.recording.row_file import read_rows
from tests.clients.runs.test_distributed import SHORT, status_of, wait_for_the_move, wait_until

pytestmark = pytest.mark.multiprocess

LAPS = SHORT.model_copy(update={"name": "laps", "path": SHORT.path.model_copy(update={"laps": 6})})
"""SHORT six times round: some 15 s of simulated time, most of it moving, so a fault lands in the move."""


def true_squeeze_and_slip(folder, arm: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From the plant's record: its ticks, the true squeeze along the grasp line [N] and the box's centre in arm
    `arm`'s grasp frame [m] (its change is the box's slip in that claw)."""
    cell = Cell(CellConfig())
    models = cell_arm_models(cell)
    truth = plant_truth(read_rows(folder / "plant.mcap"), len(models), cell.specs[0].dof)
    e_hash = internal_map(len(models))
    squeeze, in_claw = [], []
    for q, sensor, box in zip(truth["true_q"], truth["wrench_sensor_true"], truth["true_position"]):
        wrenches = []
        for k, model in enumerate(models):
            model.update_kinematics(q[k])
            wrenches.append(model.grasp_wrench_from_sensor(sensor[k]))
        e = squeeze_directions(np.array([m.position for m in models]))[0]
        squeeze.append(float((e_hash @ np.ravel(wrenches))[:3] @ e))
        claw = models[arm]
        in_claw.append(claw.rotation.T @ (box - claw.position))
    return truth["tick"], np.array(squeeze), np.array(in_claw)


@contextmanager
def kill_in_the_move(cell: DistributedCell, role: str):
    """Start `cell`, SIGKILL its `role` process a second into the move, and give the launcher's session."""
    cell.start()
    with cell.session() as session:
        wait_for_the_move(session, cell)
        cell.children[role].process.send_signal(signal.SIGKILL)
        cell.children[role].process.wait(timeout=10)
        yield session


@pytest.fixture(scope="module")
def killed_robot(tmp_path_factory) -> dict:
    """A pipelined cell whose UP6 controller is killed (SIGKILL) in the middle of the move, then left to hold
    for a second: the processes' records and the truth after the kill."""
    folder = tmp_path_factory.mktemp("killed_robot")
    cell = DistributedCell(LAPS, folder, cell="kill", clock=Clock.PIPELINED)
    try:
        with kill_in_the_move(cell, "robot/up6") as session:
            wait_until(lambda: (s := status_of(session, cell, "plant")) and s["braked"] and s, 30.0, "the brake")
            time.sleep(1.0)  # the cell held for a while
    finally:
        cell.stop()
    plant = json.loads((folder / "plant.json").read_text())
    killed_at = plant["torques_tick"]["up6"]  # the last torques the UP6's controller sent
    ticks, squeeze, in_claw = true_squeeze_and_slip(folder, arm=1)
    after = (ticks >= killed_at) & (ticks < plant["braked"].get("sv3x", {"tick": ticks[-1] + 1})["tick"])
    return {"plant": plant, "service": json.loads((folder / "service.json").read_text()), "killed_at": killed_at,
            "squeeze": squeeze[after], "in_claw": in_claw[after], "folder": folder}


def test_a_killed_robot_controllers_arm_is_held_at_once_and_the_box_kept(killed_robot):
    plant, killed_at = killed_robot["plant"], killed_robot["killed_at"]
    held = plant["braked"]["up6"]
    assert "token" in held["reason"], plant["braked"]
    assert held["tick"] - killed_at <= 20, (held, killed_at)
    # the SV3X's drives hold it only when the launcher stops its controller, at the end
    assert plant["braked"].get("sv3x", {"tick": plant["tick"]})["tick"] > held["tick"] + 500
    in_claw = killed_robot["in_claw"]
    assert len(in_claw) > 500, "the cell did not go on after the kill"
    slip = np.linalg.norm(in_claw - in_claw[0], axis=1).max()
    assert slip <= 1e-3, f"the box slipped {slip * 1e3:.2f} mm in the held UP6's claw"
    assert "lost the up6" in killed_robot["service"]["stop_reason"]


def test_a_killed_robot_controllers_report_is_at_most_a_second_old_and_the_run_merges(killed_robot):
    folder, plant = killed_robot["folder"], killed_robot["plant"]
    robot = json.loads((folder / "robot-up6.json").read_text())
    assert robot["final"] is False  # the snapshot it wrote while running
    ticks_a_second = plant["loop"]["cycles_per_s"]
    assert 0 <= killed_robot["killed_at"] - robot["tick"] <= 1.5 * ticks_a_second, (robot["tick"], ticks_a_second)
    result = merge_records(folder, LAPS)
    assert any(line.startswith("robot/up6: its report is the last one") for line in result.missing), result.missing
    assert not any(line.startswith(("service", "plant", "robot/sv3x")) for line in result.missing), result.missing
    assert len(result.log["t"]) == result.cycles  # every cycle of the service, with the plant's truth


def test_the_squeeze_stays_within_20_percent_after_a_robot_controller_is_killed(killed_robot):
    """The drives hold the lost arm, taking over its last torques; the other arm holds its grasp at once, both
    stopping alike (stop_glide), the survivor's push kept by its own wrist sensor, its loop the only one."""
    squeeze, target = killed_robot["squeeze"], LAPS.internal_force
    assert np.abs(squeeze - target).max() <= 0.2 * target, (squeeze.min(), squeeze.max(), squeeze[-1])
    assert abs(squeeze[-1] - target) <= 0.05 * target, squeeze[-1]


@pytest.fixture(scope="module")
def killed_service(tmp_path_factory) -> dict:
    """A pipelined cell whose service is killed (SIGKILL) in the middle of the move: the robots hold as soon as
    its liveliness token goes, and the plant ticks on with their holding torques for a second (the squeeze and
    slip up to the launcher's stop, when the drives take the arms)."""
    folder = tmp_path_factory.mktemp("killed_service")
    cell = DistributedCell(LAPS, folder, cell="nosrv", clock=Clock.PIPELINED)
    try:
        with kill_in_the_move(cell, "service") as session:
            robots = [wait_until(lambda a=a: (s := status_of(session, cell, f"robot/{a}")) and s["safe_hold"] and s,
                                 30.0, f"the {a}'s hold") for a in ("sv3x", "up6")]
            time.sleep(1.0)
    finally:
        cell.stop()
    held_at = min(r["hold_tick"] for r in robots)
    ticks, squeeze, in_claw = true_squeeze_and_slip(folder, arm=1)
    plant = json.loads((folder / "plant.json").read_text())
    after = (ticks >= held_at) & (ticks < min(b["tick"] for b in plant["braked"].values()))
    return {"robots": robots, "held_at": held_at, "squeeze": squeeze[after], "in_claw": in_claw[after],
            "folder": folder}


def test_a_killed_service_leaves_the_box_held_by_the_robots(killed_service):
    robots = killed_service["robots"]
    # each on the service's token, or the other's held token when that came first
    assert any(r["hold_reason"].startswith("the service process is gone") for r in robots), robots
    assert max(r["hold_tick"] for r in robots) - min(r["hold_tick"] for r in robots) <= 20, robots
    in_claw = killed_service["in_claw"]
    assert len(in_claw) > 500
    slip = np.linalg.norm(in_claw - in_claw[0], axis=1).max()
    assert slip <= 1e-3, f"the box slipped {slip * 1e3:.2f} mm in the UP6's claw"


def test_a_killed_services_rows_reach_its_last_second_and_the_run_merges(killed_service):
    folder = killed_service["folder"]
    rows = read_rows(folder / "service.mcap")
    assert not rows.complete and rows.rows > 0
    plant = json.loads((folder / "plant.json").read_text())
    ticks_a_second = plant["loop"]["cycles_per_s"]
    killed_at = killed_service["held_at"]  # the robots hold when its token goes
    assert killed_at - rows.columns["tick"][-1] <= 1.5 * ticks_a_second, (rows.columns["tick"][-1], killed_at)
    result = merge_records(folder, LAPS)
    assert any(line.startswith("service: its rows end at tick") for line in result.missing), result.missing
    assert len(result.log["t"]) == rows.rows


def test_the_squeeze_stays_within_20_percent_after_the_service_is_killed(killed_service):
    squeeze, target = killed_service["squeeze"], LAPS.internal_force
    assert np.abs(squeeze - target).max() <= 0.2 * target, (squeeze.min(), squeeze.max(), squeeze[-1])


def test_a_run_whose_process_dies_says_so_and_keeps_what_survived(tmp_path):
    """run_distributed with the UP6's controller killed in the move: the run is merged from what the processes
    recorded, the failure named, and the dead controller's report marked as not final."""
    from clients.runs.distributed import run_distributed

    killed, seen = [], []

    def kill_the_up6(sim_time: float, phase: str) -> None:
        seen.append((round(sim_time, 3), str(phase)))
        report = tmp_path / "robot-up6.json"
        if not killed and phase == "move" and sim_time > 1.0 and report.exists():
            pid = json.loads(report.read_text())["pid"]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    result, report = run_distributed(LAPS, tmp_path, clock=Clock.PIPELINED, progress=kill_the_up6)
    assert killed, (report["failure"], seen[:3], seen[-3:], len(seen))
    assert "robot/up6" in report["failure"], report["failure"]
    assert report["exit_codes"]["robot/up6"] == -signal.SIGKILL
    assert any(line.startswith("robot/up6: its report is the last one") for line in report["missing"])
    assert "lost the up6" in result.stop_reason
    assert 1000 < len(result.log["t"]) == result.cycles


def test_a_stalled_service_puts_the_arms_in_their_hold_and_stops_the_task_when_it_resumes(tmp_path):
    """SIGSTOP of the service for 0.5 s in the move: its token stays, its setpoints stop; each robot holds by
    its own rule (no setpoint for 0.3 s) and says so with its held token; the service, resumed, stops the task
    on seeing them (the robots no longer take setpoints), and the task ends, never a silent freeze."""
    hold = ["--hold-after", "0.3"]
    cell = DistributedCell(LAPS, tmp_path, cell="stall", clock=Clock.PIPELINED,
                           extra={"robot/sv3x": hold, "robot/up6": hold})
    try:
        cell.start()
        with cell.session() as session:
            wait_for_the_move(session, cell)
            service = cell.children["service"].process
            service.send_signal(signal.SIGSTOP)
            time.sleep(0.5)
            service.send_signal(signal.SIGCONT)
            robots = [wait_until(lambda a=a: (s := status_of(session, cell, f"robot/{a}")) and s["safe_hold"] and s,
                                 30.0, f"the {a}'s hold") for a in ("sv3x", "up6")]
            # one by the rule, the other by it too or at once on seeing the first one's held token
            assert any(r["hold_reason"].startswith("no setpoint for 0.3 s") for r in robots), robots
            status = wait_until(lambda: (s := status_of(session, cell, "service")) and s["state"] in ("stopped", "done")
                                and s, 30.0, "the service to stop the task")
            assert "in its safe hold" in status["stop_reason"], status["stop_reason"]
        assert cell.stop() == {"service": 0, "robot/sv3x": 0, "robot/up6": 0, "plant": 0}
    finally:
        cell.stop()
    ticks, squeeze, in_claw = true_squeeze_and_slip(tmp_path, arm=1)
    held_at = min(r["hold_tick"] for r in robots)
    plant = json.loads((tmp_path / "plant.json").read_text())
    after = (ticks >= held_at) & (ticks < min(b["tick"] for b in plant["braked"].values()))
    assert after.sum() > 100
    slip = np.linalg.norm(in_claw[after] - in_claw[after][0], axis=1).max()
    assert slip <= 1e-3, f"the box slipped {slip * 1e3:.2f} mm in the UP6's claw"
    assert np.abs(squeeze[after] - LAPS.internal_force).max() <= 0.2 * LAPS.internal_force, (
        squeeze[after].min(), squeeze[after].max())
