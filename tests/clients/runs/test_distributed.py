"""The cell as four real processes over Zenoh on loopback: equality with the in-process run, operator verbs,
shutdown, loss of a peer, and no process left behind."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from clients.builders import plant_config_for
from clients.runs.distributed import DistributedCell, run_distributed
from clients.runs.in_process import InProcessCell
from clients.runs.records import merge_records
from clients.runs.report import summarize
from service.cooperation.clock import SETPOINT_LAG, Clock
from service.cooperation.task import Phases, RectanglePath, TaskConfig, builtin_task, task_for_clock
from service.network.transport import STAMP_EVERY, query

pytestmark = pytest.mark.multiprocess

SHORT = TaskConfig(name="short", path=RectanglePath(width=0.04, height=0.03, peak_speed=0.1),
                   phases=Phases(hold=0.05, squeeze=0.1, settle=0.05, final_hold=0.05))
"""A 40 x 30 mm rectangle: three seconds of simulated time, every phase visited."""

EXACT = ("t", "phase", "priority", "squeeze_desired", "env_command", "qp_status", "qp_iterations", "fallback")


def assert_same_run(a: dict, b: dict) -> None:
    """Sample for sample: poses within 1e-9 m or rad, every other float within 1e-9 of its column's scale."""
    assert set(a) == set(b)
    for name in a:
        if name == "qp_time_us":
            continue
        x, y = np.asarray(a[name]), np.asarray(b[name])
        assert x.shape == y.shape, name
        if name in EXACT or x.dtype.kind not in "f":
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            scale = max(1.0, float(np.nanmax(np.abs(x)))) if np.isfinite(x).any() else 1.0
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-9 * scale, err_msg=name)


def assert_same_summary(a: dict, b: dict, path: str = "") -> None:
    assert a.keys() == b.keys(), path
    for k in a:
        if k in ("run_dir", "over_period") or k.endswith("_us"):  # where it is, and wall times
            continue
        if isinstance(a[k], dict):
            assert_same_summary(a[k], b[k], f"{path}.{k}")
        elif isinstance(a[k], float):
            assert a[k] == pytest.approx(b[k], rel=1e-6, abs=1e-9), f"{path}.{k}"
        else:
            assert a[k] == b[k], f"{path}.{k}"


def _compare_with_in_process(task: TaskConfig, folder: Path, clock: Clock = Clock.LOCKSTEP) -> None:
    """The distributed run on `clock` against the in-process run with the same setpoint lag (pipelined: one
    tick, and the gain the service lowers to for it)."""
    distributed, report = run_distributed(task, folder, clock=clock)
    assert report["exit_codes"] == {"service": 0, "robot/sv3x": 0, "robot/up6": 0, "plant": 0}
    assert sum(report["plant"]["misses"].values()) == 0
    for arm in ("sv3x", "up6"):  # no setpoint late, no hold before the task's last tick (one on exit is fine)
        robot = json.loads((folder / f"robot-{arm}.json").read_text())
        assert robot["late_setpoints"] == 0, arm
        assert robot["hold_tick"] is None or robot["hold_tick"] >= distributed.cycles - 1, (arm, robot["hold_reason"])
        # latency from the stamped ticks only (every STAMP_EVERY-th): frames of ticks 0..tick, setpoints of the cycles
        assert robot["sensor_latency_us"]["count"] == robot["tick"] // STAMP_EVERY + 1, arm
        assert robot["setpoint_latency_us"]["count"] == -(-distributed.cycles // STAMP_EVERY), arm
    task = task_for_clock(task, clock)[0]
    local = InProcessCell(task, plant_config_for(task), setpoint_delay=SETPOINT_LAG[clock]).run()
    assert distributed.cycles == local.cycles
    assert_same_run(local.log, distributed.log)
    assert_same_summary(summarize(local, None), summarize(distributed, None))


@pytest.mark.parametrize("clock", [Clock.LOCKSTEP, Clock.PIPELINED])
def test_a_short_run_equals_the_in_process_run(tmp_path, clock):
    _compare_with_in_process(SHORT, tmp_path, clock)


@pytest.mark.slow
def test_lockstep_rectangle_equals_the_in_process_run(tmp_path):
    _compare_with_in_process(builtin_task("rectangle"), tmp_path)


def wait_until(predicate, timeout: float, what: str):
    """Poll the cell (queries, not sleeps of a guessed length) until predicate() gives a value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def status_of(session, cell: DistributedCell, role: str) -> dict | None:
    """The process's status, or None while it gives none (not up yet, or its answer late: an error reply)."""
    answers = query(session, f"tandem/{cell.cell}/{role}/query/status", timeout=1.0)
    return answers[0] if answers and "error" not in answers[0] else None


def wait_for_the_move(session, cell: DistributedCell, after_s: float = 1.0) -> dict:
    """Wait until the service is `after_s` [s] of task time into the move; its status then."""
    return wait_until(lambda: (s := status_of(session, cell, "service")) and s["phase"] == "move"
                      and s["task_time_s"] > after_s and s, 120.0, "the move")


def _assert_all_exited(cell: DistributedCell) -> None:
    for role, child in cell.children.items():
        assert child.process.poll() is not None, f"{role} still running"


def test_operator_verbs_on_real_processes(tmp_path):
    cell = DistributedCell(SHORT, tmp_path, cell="ops", autostart=False)
    try:
        cell.start()
        with cell.session() as session:
            waiting = wait_until(lambda: (s := status_of(session, cell, "service")) and s["state"] == "waiting" and s,
                            60.0, "the service to see the arms")
            assert waiting["phase"] == "hold" and waiting["task_time_s"] == 0.0

            # the CLI: status of every process, configuration read and changed, a bad change refused
            connect = [*(a for e in cell.endpoints.values() for a in ("--connect", e)), "--lowlatency"]
            cli = [sys.executable, "-m", "clients.cli.main"]
            out = subprocess.run([*cli, "status", "--cell", "ops", "--json", *connect], capture_output=True,
                                 text=True, timeout=60)
            assert out.returncode == 0, out.stderr
            roles = {p["role"] for p in json.loads(out.stdout)["processes"]}
            assert roles == {"plant", "service", "robot/sv3x", "robot/up6"}
            bad = subprocess.run([*cli, "config", "gains.internal_ki=5000", "--cell", "ops", *connect],
                                 capture_output=True, text=True, timeout=60)
            assert bad.returncode == 2 and "gains.internal_ki" in bad.stderr and "1500" in bad.stderr
            good = subprocess.run([*cli, "config", "priority=weighted", "--cell", "ops", "--json", *connect],
                                  capture_output=True, text=True, timeout=60)
            assert good.returncode == 0, good.stderr
            assert json.loads(good.stdout)["settings"]["priority"] == "weighted"
            weighted = status_of(session, cell, "service")
            assert weighted["priority"] == "weighted" and weighted["active_priority"] == "weighted"

            # a second service for the same cell is refused
            second = subprocess.run([*cli, "serve", "--task", str(tmp_path / "task.json"), "--cell", "ops",
                                     "--no-multicast", *connect], capture_output=True, text=True, timeout=60)
            assert second.returncode == 2 and "already has a coordination service" in second.stderr

            # start, pause (the task clock comes to a stop), resume, stop
            assert query(session, "tandem/ops/service/query/command", {"command": "start"})[0]["state"] == "running"
            wait_until(lambda: status_of(session, cell, "service")["phase"] == "move", 120.0, "the move phase")
            assert query(session, "tandem/ops/service/query/command", {"command": "pause"})[0]["state"] == "paused"
            paused = status_of(session, cell, "service")
            first = wait_until(
                lambda: (s := status_of(session, cell, "service"))["cycles"] > paused["cycles"] + 600 and s,
                120.0, "the pause ramp (0.5 s) to pass")
            assert first["task_time_s"] > paused["task_time_s"], "the task slows down, it does not jump to a stop"
            later = wait_until(
                lambda: (s := status_of(session, cell, "service"))["cycles"] > first["cycles"] + 100 and s,
                60.0, "more cycles")
            assert later["task_time_s"] == first["task_time_s"], "paused, the task clock stands still"
            assert later["forces"]["squeeze_desired"] > 0.0, "the status carries the forces"
            monitor = subprocess.run([*cli, "monitor", "--cell", "ops", "--seconds", "1", *connect],
                                     capture_output=True, text=True, timeout=60)
            assert monitor.returncode == 0 and "robot/up6" in monitor.stdout and "squeeze" in monitor.stdout
            refused = query(session, "tandem/ops/service/query/command", {"command": "start"})[0]
            assert "cannot start: the task is paused" in refused["error"]
            assert query(session, "tandem/ops/service/query/command", {"command": "resume"})[0]["state"] == "running"
            wait_until(lambda: status_of(session, cell, "service")["task_time_s"] > later["task_time_s"], 60.0,
                       "resume")
            assert query(session, "tandem/ops/service/query/command", {"command": "stop"})[0]["state"] == "stopped"
            stopped = status_of(session, cell, "service")
            assert stopped["stop_reason"].startswith("operator stop")
            for role in ("robot/sv3x", "robot/up6"):
                assert not status_of(session, cell, role)["safe_hold"]

        # SIGTERM: every process exits within 2 s, cleanly
        started = time.monotonic()
        codes = cell.stop()
        assert time.monotonic() - started < 4 * 2.0
        assert codes == {"service": 0, "robot/sv3x": 0, "robot/up6": 0, "plant": 0}
        result = merge_records(tmp_path, SHORT)
        assert result.stop_reason.startswith("operator stop")
    finally:
        cell.stop()
        _assert_all_exited(cell)


def test_a_lost_arm_stops_the_task_and_the_other_arm_holds_at_once(tmp_path):
    cell = DistributedCell(SHORT, tmp_path, cell="loss", autostart=False)
    try:
        cell.start()
        with cell.session() as session:
            wait_until(lambda: (s := status_of(session, cell, "service")) and s["state"] == "waiting", 60.0,
                       "the service")
            query(session, "tandem/loss/service/query/command", {"command": "start"})
            # the UP6's controller dies without a word: the service sees its token go and stops the task
            cell.children["robot/up6"].process.kill()
            status = wait_until(lambda: (s := status_of(session, cell, "service")) and s["lost_arms"] and s, 30.0,
                           "the service to notice the lost arm")
            assert status["lost_arms"] == ["up6"] and status["state"] == "stopped"
            # and the plant's drives hold the UP6 instead of applying its last torques (or waiting for more)
            plant = wait_until(lambda: (s := status_of(session, cell, "plant")) and "up6" in s["braked"] and s, 30.0,
                          "the plant to hold the UP6")
            assert "token" in plant["braked"]["up6"]["reason"] and "sv3x" not in plant["braked"]
            assert plant["misses"]["sv3x"] == 0
            assert "lost the up6 robot controller" in status["stop_reason"]
            # the SV3X's controller saw the UP6's token go too: it holds its grasp by itself
            hold = wait_until(lambda: (s := status_of(session, cell, "robot/sv3x")) and s["safe_hold"] and s, 30.0,
                              "the SV3X's safe hold")
            # (or, should the plant's word come first, because the drives took the UP6)
            reasons = ("the robot/up6 process is gone", "the plant's drives hold the up6")
            assert hold["hold_reason"].startswith(reasons), hold["hold_reason"]
        codes = cell.stop()
        assert codes["robot/sv3x"] == 0 and codes["plant"] == 0
    finally:
        cell.stop()
        _assert_all_exited(cell)


def test_real_time_keeps_the_wall_clock(tmp_path):
    """1 kHz of wall time whatever the others do: ticks follow the clock; lateness is counted, not waited for."""
    cell = DistributedCell(SHORT, tmp_path, cell="rt", clock=Clock.REALTIME, extra={"plant": ["--max-seconds", "2.0"]})
    try:
        cell.start()
        plant = cell.children["plant"].process
        plant.wait(timeout=120)
        assert plant.returncode == 0, cell.tail("plant")
        report = json.loads((tmp_path / "plant.json").read_text())
        assert report["tick"] == 2000
        wall = report["loop"]["wall_s"]
        # never ahead of the clock; behind it only by the periods the plant itself overran (counted), and
        # far from lockstep's pace on this machine (about 350 ticks/s, 5.7 s)
        assert 0.98 * 2.0 <= wall <= 2.0 + 0.002 * report["overruns"] + 0.5
        assert set(report["late"]) == {"sv3x", "up6"}
        cell.stop()
        for arm in ("sv3x", "up6"):
            robot = json.loads((tmp_path / f"robot-{arm}.json").read_text())
            assert robot["clock"] == "realtime" and robot["commands"] > 0
        service = json.loads((tmp_path / "service.json").read_text())  # the gain for late setpoints
        assert any("internal_ki 1300 -> 400" in event for event in service["events"]), service["events"]
    finally:
        cell.stop()
        _assert_all_exited(cell)


def test_real_time_counts_no_lateness_for_an_arm_whose_controller_is_gone(tmp_path):
    """A stopped controller sends nothing more: the plant stops counting its ticks late once its token goes
    (it used to count every tick of a stopping cell's last moments)."""
    cell = DistributedCell(SHORT, tmp_path, cell="gone", clock=Clock.REALTIME,
                           extra={"plant": ["--max-seconds", "4.0"]})
    try:
        cell.start()
        with cell.session() as session:
            wait_until(lambda: (s := status_of(session, cell, "plant")) and s["tick"] > 500 and s, 120.0,
                       "the plant's ticks")
            cell.children["robot/up6"].process.send_signal(signal.SIGTERM)
            cell.children["robot/up6"].process.wait(timeout=10)
            plant = cell.children["plant"].process
            plant.wait(timeout=60)
        report = json.loads((tmp_path / "plant.json").read_text())
        assert report["tick"] == 4000
        # more than half of the run without the UP6: had those ticks counted, its late count would be > 1500
        # (3350 before the fix); while it runs, ordinary scheduling leaves some 6-30 % of its ticks late
        # (90-333 measured, by how loaded the machine is)
        assert report["late"]["up6"] < 1000, report["late"]
    finally:
        cell.stop()
        _assert_all_exited(cell)


def test_processes_find_each_other_through_a_router(tmp_path, tcp_endpoints):
    """tandem router: every process connects to it alone (no mesh, no multicast) and the task runs."""
    from clients.runs.distributed import follow

    (endpoint,) = tcp_endpoints(1)
    router = subprocess.Popen([sys.executable, "-m", "clients.cli.main", "router", "--listen", endpoint],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    cell = DistributedCell(SHORT, tmp_path, cell="routed", router=endpoint)
    try:
        cell.start()
        with cell.session() as session:
            assert follow(cell, session, 300.0) == "done"
        assert cell.stop() == {"service": 0, "robot/sv3x": 0, "robot/up6": 0, "plant": 0}
        assert merge_records(tmp_path, SHORT).cycles > 2000
    finally:
        cell.stop()
        router.send_signal(signal.SIGTERM)
        try:
            router.wait(timeout=5)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()
        _assert_all_exited(cell)
    assert router.returncode == 0


def test_a_launcher_killed_outright_leaves_no_process(tmp_path):
    """The launcher dies without a word (os._exit, as under SIGKILL): its four processes stop by themselves."""
    import os
    import textwrap

    script = tmp_path / "launcher.py"
    script.write_text(textwrap.dedent(f"""
        import os, time
        from pathlib import Path
        from clients.runs.distributed import DistributedCell
        from tests.clients.runs.test_distributed import SHORT
        cell = DistributedCell(SHORT, Path({str(tmp_path)!r}), cell="orphan", autostart=False)
        cell.start()
        print(" ".join(str(c.process.pid) for c in cell.children.values()), flush=True)
        time.sleep(3.0)
        os._exit(1)
    """))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[3])
    pids = [int(p) for p in out.stdout.split()]
    assert len(pids) == 4, out.stderr

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True

    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.1)
    left = [p for p in pids if alive(p)]
    for p in left:  # never leave them, even when the test fails
        os.kill(p, signal.SIGKILL)
    assert not left, f"processes {left} outlived their launcher"
