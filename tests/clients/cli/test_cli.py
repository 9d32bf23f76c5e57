"""The command line: `tandem models fk`, bad input, `tandem run hold --json`."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from models.arms import ARMS
from models.dh import forward_kinematics
from service.cooperation.clock import Clock


def tandem(*args):
    return subprocess.run([sys.executable, "-m", "clients.cli.main", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("arm", ["up6", "sv3x"])
def test_fk_json_is_one_object_with_the_dh_pose(arm):
    q = [0.1, -0.5, 0.3, 1.0, -0.7, 2.0]
    result = tandem("models", "fk", arm, *map(str, q), "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)  # exactly one object: json.loads refuses trailing text
    assert set(out) == {"arm", "position", "rotation"} and out["arm"] == arm
    pose = forward_kinematics(ARMS[arm].dh, np.array(q))
    np.testing.assert_allclose(out["position"], pose[:3, 3] + [0, 0, ARMS[arm].base_height], atol=1e-12)
    np.testing.assert_allclose(out["rotation"], pose[:3, :3], atol=1e-12)


@pytest.mark.parametrize(
    "args, words",
    [
        (["ur5", "0", "0", "0", "0", "0", "0"], "unknown arm 'ur5'"),
        (["up6", "0", "0", "0"], "expected 6 joint angles"),
        (["up6", "0", "0", "0", "0", "0", "0", "0"], "expected 6 joint angles"),
        (["up6", "0", "0", "zero", "0", "0", "0"], "Q3 must be a number"),
        (["sv3x", "0", "0", "0", "inf", "0", "0"], "Q4 must be a finite number"),
        (["sv3x", "0", "0", "0", "0", "nan", "0"], "Q5 must be a finite number"),
    ],
)
def test_bad_fk_input_gets_one_line_and_status_2(args, words):
    result = tandem("models", "fk", *args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], result.stderr
    assert result.stdout == ""


def test_run_hold_json_reports_what_it_measured():
    result = tandem("run", "hold", "--seconds", "0.5", "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["cycles"] == 500
    assert out["box_drift_mm"] < 0.1
    assert out["sensor_vertical_force_sum_N"] == pytest.approx(out["box_weight_N"], rel=0.02)


def test_stability_region_json():
    result = tandem("stability", "region", "--T", "0.002", "--xi", "0.7", "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["T"] == 0.002 and out["xi"] == 0.7
    assert set(out["omega_max"]) == {"paper", "routh_hurwitz", "exact_delay", "discrete"}
    assert out["omega_max"]["paper"] == pytest.approx(min(2 * 0.7 / 0.002, 1 / (2 * 0.7 * 0.002)))


@pytest.mark.parametrize(
    "args, words",
    [(["--T", "0", "--xi", "1"], "T must be a finite number > 0"), (["--T", "0.001", "--xi", "-2"], "xi must be"),
     (["--T", "fast"], "T must be a number")],
)
def test_stability_bad_input_one_line_status_2(args, words):
    result = tandem("stability", "region", *args, "--json")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0]


def test_stability_choice_goes_into_a_task_file(tmp_path):
    from service.cooperation.task import load_task
    from service.stability import omega_max

    result = tandem("stability", "choose", "--T", "0.002", "--mass", "8", "--margin", "0.1", "--toml")
    assert result.returncode == 0, result.stderr
    task_file = tmp_path / "task.toml"
    task_file.write_text('name = "chosen"\n' + result.stdout)
    task = load_task(task_file)
    w = 0.1 * omega_max(1.0, 0.002)["discrete"]
    assert task.impedance.mass[0] == 8.0
    assert task.impedance.stiffness[1] == pytest.approx(w * w * 8.0)
    assert task.impedance.damping[2] == pytest.approx(2 * w * 8.0)


def test_bench_cycle_json_reports_every_part():
    result = tandem("bench", "cycle", "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["cycles"] > 1000
    assert set(out["robots"]) == {"sv3x", "up6"}
    for part in [out["service"], out["plant"], *out["robots"].values()]:
        assert 0 < part["median_us"] <= part["p99_us"] <= part["max_us"]
    assert out["loop_cycles_per_s"] > 0


def test_bench_solvers_json_is_one_object_even_with_qpoases(tmp_path):
    """qpOASES prints a banner to stdout from C; --json must still print exactly one JSON object."""
    result = tandem("bench", "solvers", "--json", "--backend", "casadi:qpoases", "--generated", "2", "--stride",
                    "400", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert {r["backend"] for r in out["results"]} == {"casadi:qpoases"}


def test_bench_solvers_refuses_an_unknown_backend():
    result = tandem("bench", "solvers", "--backend", "qpsolvers:nope")
    assert result.returncode == 2
    assert "backend 'qpsolvers:nope' is not installed here; installed:" in result.stderr


def test_a_verb_stuck_after_its_answer_exits_and_says_where():
    code = "import time; from clients.cli.network import exit_if_stuck; exit_if_stuck(0.2, 'monitor'); time.sleep(30)"
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20)
    assert done.returncode == 0 and time.monotonic() - t0 < 10
    assert "did not close within 0.2 s" in done.stderr
    assert "File" in done.stderr  # the stacks of where it was stuck


SHORT_TASK = """name = "short"
[path]
kind = "rectangle"
width = 0.02
height = 0.015
[phases]
hold = 0.05
squeeze = 0.1
settle = 0.05
final_hold = 0.05
"""


def test_run_pipelined_in_process_is_the_run_with_setpoints_a_tick_late(tmp_path):
    """`tandem run --clock pipelined` without --distributed: what the pipelined cell does, in one process (the
    lowered gain, the setpoints applied one tick late), so a distributed pipelined run can be checked by hand."""
    from clients.builders import plant_config_for
    from clients.runs.in_process import InProcessCell
    from clients.runs.report import summarize
    from service.cooperation.task import load_task, task_for_clock

    path = tmp_path / "short.toml"
    path.write_text(SHORT_TASK)
    result = tandem("run", str(path), "--clock", "pipelined", "--json", "--out", str(tmp_path / "runs"))
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    task = task_for_clock(load_task(str(path)), Clock.PIPELINED)[0]
    expected = summarize(InProcessCell(task, plant_config_for(task), setpoint_delay=1).run(), None)
    assert out["clock"] == "pipelined" and out["cycles"] == expected["cycles"]
    assert out["internal_force_error_N"]["max"] == pytest.approx(expected["internal_force_error_N"]["max"], rel=1e-12)


def test_run_clock_refused_naming_what_is_allowed():
    """realtime in one process: our one line; a clock that is none: typer's refusal, naming the clocks (and
    --help lists them), for every process's verb."""
    result = tandem("run", "rectangle", "--clock", "realtime", "--json")
    assert result.returncode == 2 and result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "clock realtime needs --distributed" in lines[0], result.stderr
    wide = {**os.environ, "COLUMNS": "200"}  # rich wraps its panels to the terminal's width
    for verb in (["run", "rectangle"], ["plant"], ["robot", "up6"], ["serve"]):
        bad = subprocess.run([sys.executable, "-m", "clients.cli.main", *verb, "--clock", "fast"], capture_output=True,
                             text=True, timeout=120, env=wide)
        assert bad.returncode == 2 and bad.stdout == ""
        assert "'fast' is not one of 'lockstep', 'pipelined', 'realtime'" in bad.stderr, bad.stderr
        usage = subprocess.run([sys.executable, "-m", "clients.cli.main", *verb[:1], "--help"], capture_output=True,
                               text=True, timeout=120, env=wide)
        assert "--clock" in usage.stdout and "lockstep|pipelined|realtime" in usage.stdout, usage.stdout
        assert "--mode" not in usage.stdout


def test_a_run_that_ends_in_a_safe_stop_exits_3_with_the_reason(tmp_path):
    """The run folder is written, the summary printed, and the exit status says the task did not complete;
    two runs of one task in one second get folders of their own."""
    task = tmp_path / "tight.toml"
    task.write_text('name = "tight"\n[limits]\ninternal_force_error = 0.01\n[phases]\nhold = 0.05\n'
                    'squeeze = 0.05\n[path]\nkind = "waypoints"\npoints = [[0.2, 0.01, 0.0]]\n')
    first = tandem("run", str(task), "--json", "--out", str(tmp_path / "runs"))
    assert first.returncode == 3, first.stderr
    summary = json.loads(first.stdout)
    assert summary["stop_reason"] and summary["stop_reason"] in first.stderr
    assert first.stderr.count("\n") == 1
    second = tandem("run", str(task), "--json", "--out", str(tmp_path / "runs"))
    assert second.returncode == 3
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(folders) == 2 and folders[0] != folders[1], folders
    assert json.loads(second.stdout)["run_dir"] != summary["run_dir"]


def test_run_folders_started_in_one_second_are_apart(tmp_path):
    from clients.runs.report import new_run_dir

    folders = [new_run_dir(tmp_path, "rectangle") for _ in range(3)]
    assert len({f.name for f in folders}) == 3 and all(f.is_dir() and not any(f.iterdir()) for f in folders)


@pytest.mark.parametrize("verb", [["monitor", "--seconds", "1"], ["status"], ["task", "start"]])
def test_an_operator_verb_to_a_dead_endpoint_says_so_in_one_line(verb, tcp_endpoints):
    (dead,) = tcp_endpoints(1)  # a free port: nobody listens there
    result = tandem(*verb, "--connect", dead)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and f"connecting to {dead}" in lines[0], result.stderr


def test_a_distributed_run_says_what_it_was_not():
    """Deadline misses, late torques and an arm held by its drives before the task's end are each named; a
    clean run's report gives no warning, nor do the holds at the end (the launcher stops the controllers)."""
    from clients.cli.main import distributed_warnings

    clean = {"tick": 5000, "misses": {"sv3x": 0, "up6": 0}, "late_share": {"sv3x": 0.0, "up6": 0.0005},
             "braked": {"sv3x": {"tick": 4990, "reason": "its controller's liveliness token went"}}}
    assert distributed_warnings(clean, Clock.LOCKSTEP, task_ticks=4453) == []
    faulty = {**clean, "misses": {"sv3x": 0, "up6": 3}, "late_share": {"sv3x": 0.0, "up6": 0.02},
              "braked": {"up6": {"tick": 900, "reason": "no torques for 20 ticks"}}}
    warnings = distributed_warnings(faulty, Clock.PIPELINED, task_ticks=4453)
    assert len(warnings) == 3
    assert "deadline passed 3 times" in warnings[0] and "up6 2.00%" in warnings[1]
    assert "up6's drives held it from tick 900: no torques for 20 ticks" in warnings[2]
    assert not any("deadline" in w for w in distributed_warnings(faulty, Clock.REALTIME, task_ticks=4453))


def test_a_task_the_cell_cannot_hold_is_refused_in_one_line(tmp_path):
    task = tmp_path / "weak.toml"
    task.write_text('name = "weak"\ngrasp = "frictional"\ninternal_force = 20\n')
    out = tandem("run", str(task), "--out", str(tmp_path))
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert out.stderr.startswith("tandem: internal_force 20 N: the pads hold") and "at least" in out.stderr
    assert not any(tmp_path.glob("weak-*")), "a run folder for a task refused"
