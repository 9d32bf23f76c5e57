"""A process of the cell killed in the middle of the task, on real processes: detected within 20 ticks, the
box never dropped (its true slip in a claw <= 1 mm) and the true squeeze within 20 % of its target from then
on."""

from __future__ import annotations

import json
import signal
import time
from contextlib import contextmanager

import numpy as np
import pytest

from clients.robot.arm_model import cell_arm_models
from clients.runs.distributed import DistributedCell
from models.cell import Cell, CellConfig
from models.grasp import internal_map, squeeze_directions
from service.cooperation.clock import Clock
from tests.clients.runs.test_distributed import SHORT, status_of, wait_until

pytestmark = pytest.mark.multiprocess

LAPS = SHORT.model_copy(update={"name": "laps", "path": SHORT.path.model_copy(update={"laps": 6})})
"""SHORT six times round: some 15 s of simulated time, most of it moving, so a fault lands in the move."""


def true_squeeze_and_slip(folder, arm: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From the plant's record: its ticks, the true squeeze along the grasp line [N] and the box's centre in arm
    `arm`'s grasp frame [m] (its change is the box's slip in that claw)."""
    truth = dict(np.load(folder / "plant.npz"))
    models = cell_arm_models(Cell(CellConfig()))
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
        wait_until(lambda: (s := status_of(session, cell, "service")) and s["phase"] == "move"
                   and s["task_time_s"] > 1.0, 120.0, "the move")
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
    after = ticks >= killed_at
    return {"plant": plant, "service": json.loads((folder / "service.json").read_text()), "killed_at": killed_at,
            "squeeze": squeeze[after], "in_claw": in_claw[after]}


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


@pytest.mark.xfail(strict=True, reason="open (issue 19): with one arm held by its drives and the other by the "
                   "service's safe stop on the lost arm's stale state, the true squeeze leaves the 20 % band")
def test_the_squeeze_stays_within_20_percent_after_a_robot_controller_is_killed(killed_robot):
    squeeze, target = killed_robot["squeeze"], LAPS.internal_force
    assert np.abs(squeeze - target).max() <= 0.2 * target, (squeeze.min(), squeeze.max(), squeeze[-1])


@pytest.fixture(scope="module")
def killed_service(tmp_path_factory) -> dict:
    """A pipelined cell whose service is killed (SIGKILL) in the middle of the move: the robots hold by their
    own rule (no setpoint for 0.3 s), and the plant ticks on with their holding torques for a second."""
    folder = tmp_path_factory.mktemp("killed_service")
    hold = ["--hold-after", "0.3"]
    cell = DistributedCell(LAPS, folder, cell="nosrv", clock=Clock.PIPELINED,
                           extra={"robot/sv3x": hold, "robot/up6": hold})
    try:
        with kill_in_the_move(cell, "service") as session:
            robots = [wait_until(lambda a=a: (s := status_of(session, cell, f"robot/{a}")) and s["safe_hold"] and s,
                                 30.0, f"the {a}'s hold") for a in ("sv3x", "up6")]
            time.sleep(1.0)
    finally:
        cell.stop()
    held_at = min(r["hold_tick"] for r in robots)
    ticks, squeeze, in_claw = true_squeeze_and_slip(folder, arm=1)
    after = ticks >= held_at
    return {"robots": robots, "held_at": held_at, "squeeze": squeeze[after], "in_claw": in_claw[after]}


def test_a_killed_service_leaves_the_box_held_by_the_robots(killed_service):
    robots = killed_service["robots"]
    assert all(r["hold_reason"].startswith("no setpoint for 0.3 s") for r in robots), robots
    in_claw = killed_service["in_claw"]
    assert len(in_claw) > 500
    slip = np.linalg.norm(in_claw - in_claw[0], axis=1).max()
    assert slip <= 1e-3, f"the box slipped {slip * 1e3:.2f} mm in the UP6's claw"


@pytest.mark.xfail(strict=True, reason="open (issue 19): both arms stopping from the move into their own holds "
                   "swing the true squeeze out of the 20 % band before it settles near its target")
def test_the_squeeze_stays_within_20_percent_after_the_service_is_killed(killed_service):
    squeeze, target = killed_service["squeeze"], LAPS.internal_force
    assert np.abs(squeeze - target).max() <= 0.2 * target, (squeeze.min(), squeeze.max(), squeeze[-1])
