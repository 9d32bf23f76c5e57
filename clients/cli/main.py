"""`tandem`: the command line. Thin: it parses, calls the packages, and prints tables or JSON.

Bad input gets one line on stderr naming the problem, and exit status 2.
"""

from __future__ import annotations

import json
import math
import os
import sys
from contextlib import contextmanager
from typing import Annotated

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from clients.cli.common import CELL_FAILED_EXIT, exit_if_stopped, fail, task_config
from clients.cli.network import register as register_network
from clients.cli.network import rt_priority_option
from service.cooperation.clock import Clock

app = typer.Typer(no_args_is_help=True, add_completion=False, help="tandem: two arms carrying one object.")
models_app = typer.Typer(no_args_is_help=True, help="The arm and cell models.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that write reports.")
app.add_typer(models_app, name="models")
app.add_typer(bench_app, name="bench")
register_network(app)

console = Console()


def emit_report(report: dict, out: str | None, as_json: bool) -> bool:
    """Write the JSON report to `out` if given; print it if --json. True when the caller is done."""
    if out:
        with open(out, "w") as f:
            json.dump(report, f, indent=2)
    if as_json:
        print(json.dumps(report))
    return as_json


@contextmanager
def c_stdout_to_stderr(active: bool = True):
    """Send what C libraries print to stdout (qpOASES prints a banner) to stderr, so --json stays one object."""
    if not active:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def parse_angles(values: list[str], count: int) -> np.ndarray:
    """Joint angles [rad] from command-line words: exactly `count` finite numbers."""
    if len(values) != count:
        fail(f"expected {count} joint angles in rad, got {len(values)}")
    out = []
    for i, word in enumerate(values, start=1):
        try:
            value = float(word)
        except ValueError:
            fail(f"Q{i} must be a number in rad, got {word!r}")
        if not math.isfinite(value):
            fail(f"Q{i} must be a finite number in rad, got {word!r}")
        out.append(value)
    return np.array(out)


@models_app.command("fk", context_settings={"ignore_unknown_options": True, "allow_extra_args": False})
def models_fk(
    arm: Annotated[str, typer.Argument(help="up6 or sv3x")],
    q: Annotated[list[str], typer.Argument(help="six joint angles Q1..Q6 [rad] (DH variables)")],
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """The flange pose (DH frame 6) in the arm's base frame (mounting plate), for joint angles in rad."""
    from models.arms import ARMS
    from models.dh import forward_kinematics

    if "--json" in q:  # ignore_unknown_options lets the flag land among the angles
        q = [w for w in q if w != "--json"]
        as_json = True
    name = arm.lower()
    if name not in ARMS:
        fail(f"unknown arm {arm!r}: expected one of {', '.join(ARMS)}")
    spec = ARMS[name]
    angles = parse_angles(q, spec.dof)
    pose = forward_kinematics(spec.dh, angles)
    pose[2, 3] += spec.base_height
    position = pose[:3, 3].tolist()
    rotation = pose[:3, :3].tolist()
    if as_json:
        print(json.dumps({"arm": name, "position": position, "rotation": rotation}))
        return
    table = Table(title=f"{name} flange pose in the base frame")
    table.add_column("")
    table.add_column("x")
    table.add_column("y")
    table.add_column("z")
    table.add_row("position [m]", *(f"{v:+.6f}" for v in position))
    for i, row in enumerate(rotation):
        table.add_row(f"rotation row {i + 1}", *(f"{v:+.6f}" for v in row))
    console.print(table)


@models_app.command("check", help="Run the model checks (compilation, MuJoCo vs Pinocchio vs DH, Jacobians, holding, "
                                  "statics, friction, workspace).")
def models_check(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    from clients.checks.models import ALL_CHECKS

    results = []
    with console.status("checking models...") as status:
        for check in ALL_CHECKS:
            status.update(f"{check.__doc__.splitlines()[0]}")
            results.extend(check())
    passed = all(r.passed for r in results)
    if as_json:
        print(json.dumps({"passed": passed, "checks": [r.as_dict() for r in results]}))
    else:
        table = Table(title="model checks")
        for col in ("check", "measured", "limit", "unit", "result"):
            table.add_column(col)
        for r in results:
            mark = "[green]pass[/green]" if r.passed else "[red]FAIL[/red]"
            table.add_row(r.name + (f" ({r.detail})" if r.detail else ""), f"{r.value:.3g}", f"{r.limit:.3g}", r.unit,
                          mark)
        console.print(table)
    if not passed:
        raise typer.Exit(code=1)


@bench_app.command("plant")
def bench_plant(
    seconds: Annotated[float, typer.Option(help="simulated time to step [s]", min=0.1, max=600.0)] = 5.0,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    out: Annotated[str | None, typer.Option(help="also write the JSON report to this file")] = None,
) -> None:
    """Wall time of one 1 ms control step of the whole cell (physics substeps, sensors)."""
    from clients.bench.plant import bench_plant as run

    report = run(seconds)
    if emit_report(report, out, as_json):
        return
    table = Table(title=f"plant step, {report['steps']} steps of {report['control_period_s'] * 1e3:g} ms")
    for col in ("median [us]", "p99 [us]", "max [us]", "goal median [us]", "substeps"):
        table.add_column(col)
    table.add_row(
        f"{report['median_us']:.1f}",
        f"{report['p99_us']:.1f}",
        f"{report['max_us']:.1f}",
        f"{report['goal_median_us']:.0f}",
        str(report["substeps"]),
    )
    console.print(table)


def _run_hold(seconds: float, noise: bool, as_json: bool) -> None:
    from clients.plant.plant import Plant, PlantConfig
    from clients.plant.sensors import SensorConfig
    from clients.robot.gravity_hold import GravityHold, run_hold
    from models.arms import GRAVITY

    plant = Plant(PlantConfig(sensors=SensorConfig() if noise else SensorConfig.exact()))
    with console.status(f"holding the box for {seconds:g} s of simulated time..."):
        report = run_hold(plant, GravityHold(plant), seconds)
    weight = plant.cell.box.mass * GRAVITY
    summary = {
        "task": "hold",
        "cycles": report.cycles,
        "duration_s": report.duration,
        "box_drift_mm": report.box_drift * 1e3,
        "grasp_drift_mm": report.grasp_drift * 1e3,
        "sensor_vertical_force_sum_N": report.vertical_force_sum,
        "box_weight_N": weight,
        "max_torque_ratio": report.max_torque_ratio,
        "sensor_noise": noise,
    }
    if as_json:
        print(json.dumps(summary))
        return
    table = Table(title="hold under gravity compensation")
    table.add_column("quantity")
    table.add_column("value")
    table.add_row("cycles (1 ms)", str(report.cycles))
    table.add_row(escape("box drift [mm]"), f"{summary['box_drift_mm']:.4f}")
    table.add_row(escape("grasp-frame drift [mm]"), f"{summary['grasp_drift_mm']:.4f}")
    table.add_row(escape("sensors' vertical force sum [N]"),
                  f"{report.vertical_force_sum:.3f} (box weight {weight:.3f})")
    table.add_row("largest torque / limit", f"{report.max_torque_ratio:.3f}")
    console.print(table)


def print_summary(summary: dict) -> None:
    """The run summary as a table."""
    table = Table(title=f"task {summary['task']}: {summary['cycles']} cycles, motion phase, true values")
    table.add_column("quantity")
    table.add_column("max")
    table.add_column("rms")
    for axis, stats in summary["position_error_mm"].items():
        if stats is None:
            table.add_row(escape(f"position error {axis} [mm]"), "force-controlled", "")
            continue
        table.add_row(escape(f"position error {axis} [mm]"), f"{stats['max']:.4f}", f"{stats['rms']:.4f}")
    o = summary["orientation_error_mrad"]
    table.add_row(escape("orientation error [mrad]"), f"{o['max']:.4f}", f"{o['rms']:.4f}")
    i = summary["internal_force_error_N"]
    table.add_row(escape("internal force error [N]"), f"{i['max']:.4f}", f"{i['rms']:.4f}")
    if "external_force_error_N" in summary:
        e = summary["external_force_error_N"]
        table.add_row(escape("external force error, steady sliding [N]"), f"{e['max']:.4f}", f"{e['rms']:.4f}")
    for kind, stats in summary.get("estimators_force_z_error_N", {}).items():
        table.add_row(escape(f"F_e estimate {kind}, error along z [N]"), f"{stats['max']:.4f}", f"{stats['rms']:.4f}")
    console.print(table)
    qp = summary["qp"]
    console.print(
        f"QP: {qp['solves']} solves, {qp['fast_path']} on the fast path, {qp['failures']} failures, "
        f"{qp['fallbacks']} fallbacks; stop: {summary['stop_reason'] or 'none (completed)'}"
    )
    console.print(f"run folder: {summary['run_dir']}")


@bench_app.command("cycle")
def bench_cycle_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    out: Annotated[str | None, typer.Option(help="also write the JSON report to this file")] = None,
) -> None:
    """Time of the service's cycle and of each robot controller's, median and p99, and the loop rate."""
    from clients.bench.cycle import bench_cycle

    with console.status("running a short rectangle and timing every part of each cycle..."):
        report = bench_cycle()
    if emit_report(report, out, as_json):
        return
    table = Table(title=f"control cycle, {report['cycles']} cycles")
    for col in ("part", "median [us]", "p99 [us]", "max [us]", "goal p99 [us]"):
        table.add_column(escape(col))
    goals = report["goals"]
    table.add_row("service", *(f"{report['service'][k]:.1f}" for k in ("median_us", "p99_us", "max_us")),
                  f"{goals['service_p99_us']:.0f}")
    for name, stats in report["robots"].items():
        table.add_row(f"robot {name}", *(f"{stats[k]:.1f}" for k in ("median_us", "p99_us", "max_us")),
                      f"{goals['robot_p99_us']:.0f}")
    table.add_row("plant", *(f"{report['plant'][k]:.1f}" for k in ("median_us", "p99_us", "max_us")), "")
    console.print(table)
    console.print(f"loop: {report['loop_cycles_per_s']:.0f} cycles/s (goal {goals['loop_cycles_per_s']:.0f}); "
                  f"QP fast path in {100 * report['qp_fast_path_share']:.0f} % of cycles")


@bench_app.command("solvers")
def bench_solvers_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    out: Annotated[str, typer.Option(help="folder for the report (JSON and plot)")] = "runs/bench_solvers",
    tolerance: Annotated[str, typer.Option(help="tolerance profile: low, mid, high")] = "mid",
    backend: Annotated[list[str] | None, typer.Option(help="backends to run (repeat); default: all installed")] = None,
    stride: Annotated[int, typer.Option(help="record every n-th cycle of the runs", min=1, max=1000)] = 5,
    generated: Annotated[int, typer.Option(help="generated problems per arm count", min=1, max=10000)] = 100,
) -> None:
    """Every QP backend on the loop's recorded problems and on generated ones, side by side."""
    from pathlib import Path

    from clients.bench.solvers import bench_solvers, plot_times
    from solvers.backends import TOLERANCES

    if tolerance not in TOLERANCES:
        fail(f"tolerance must be one of {', '.join(TOLERANCES)}, got {tolerance!r}")
    from solvers.backends import available_backends

    installed = available_backends()
    for name in backend or []:
        if name not in installed:
            fail(f"backend {name!r} is not installed here; installed: {', '.join(installed)}")
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    with console.status("recording and solving...") as status, c_stdout_to_stderr(as_json):
        report = bench_solvers(backend, tolerance, stride, generated, progress=status.update)
    plot_times(report, str(folder / "solvers.png"))
    slim = {**report, "results": [{k: v for k, v in r.items() if k != "times_us"} for r in report["results"]]}
    (folder / "solvers.json").write_text(json.dumps(slim, indent=2))
    if as_json:
        print(json.dumps(slim))
        return
    table = Table(title=f"distribution QPs, tolerance {tolerance}, QP stages forced")
    for col in ("problem set", "backend", "median [us]", "p99 [us]", "sgm [us]", "update+solve p99 [us]",
                "failures", "max primal res"):
        table.add_column(escape(col))
    for r in slim["results"]:
        if "median_us" not in r:
            table.add_row(r["problem_set"], r["backend"], "-", "-", "-", "-", str(r["failures"]), "-")
            continue
        table.add_row(r["problem_set"], r["backend"], f"{r['median_us']:.1f}", f"{r['p99_us']:.1f}",
                      f"{r['sgm_us']:.1f}", f"{r['update_solve_p99_us']:.1f}", str(r["failures"]),
                      f"{r['primal_residual_max']:.1e}")
    console.print(table)
    for name, t in slim["default_path"].items():
        console.print(f"default path on {name}: median {t['median_us']:.1f} us, p99 {t['p99_us']:.1f} us "
                      f"({100 * t['fast_share']:.0f} % on the fast path)")
    console.print(f"report: {folder / 'solvers.json'}, {folder / 'solvers.png'}")


@bench_app.command("loop")
def bench_loop_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    out: Annotated[str, typer.Option(help="folder for the report (JSON and plot)")] = "runs/bench_loop",
    distributed: Annotated[bool, typer.Option(help="also the four processes, lockstep and pipelined, each "
                                                      "beside the bare ring of its pattern")]
    = False,
    realtime: Annotated[float, typer.Option(help="also real time at 1 kHz for this long [s] (0: not)", min=0.0,
                                            max=600.0)] = 0.0,
    rt_priority: rt_priority_option("the plant and robot controllers in the real-time run") = None,
    pairs: Annotated[int, typer.Option(help="(bare ring, cell) runs back to back per clock; the median ratio's "
                                            "pair is the clock's figure", min=1, max=20)] = 3,
) -> None:
    """The closed loop's rate: in process, the service for N arms, and over Zenoh (lockstep, pipelined, real
    time)."""
    from pathlib import Path

    from clients.bench.loop import bench_loop, plot_loop

    if rt_priority is not None and not realtime:
        fail("--rt-priority applies to the real-time run: give --realtime SECONDS too")

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    with console.status("in-process loop...") as status:
        report = bench_loop(distributed, realtime, progress=status.update, rt_priority=rt_priority, pairs=pairs)
    (folder / "loop.json").write_text(json.dumps(report, indent=2))
    plot_loop(report, str(folder / "loop.png"))
    if as_json:
        print(json.dumps(report))
        return
    goals = report["goals"]
    table = Table(title="closed loop")
    for col in ("what", "figure", "goal", "met"):
        table.add_column(escape(col))
    met = report["goals_met"]
    table.add_row("in process, 2 arms [cycles/s]", f"{report['in_process']['cycles_per_s']:.0f}",
                  f">= {goals['in_process_cycles_per_s']:.0f}", str(met["in_process_cycles_per_s"]))
    for s, ratio in zip(report["service_scaling"], report["service_scaling_per_arm_ratio"]):
        table.add_row(f"service cycle, {s['arms']} arms [us]", f"{s['median_us']:.0f} (p99 {s['p99_us']:.0f}); "
                      f"per arm x{ratio:.2f} of N = 2", "no worse than linear", "")
    own = report.get("node_work", {}).get("median_us_per_cycle", {})
    for clock, d in report.get("distributed", {}).items():
        table.add_row(f"{clock}, 4 processes [cycles/s]", f"{d['cycles_per_s']:.0f}",
                      f">= {goals['distributed_cycles_per_s']:.0f}", str(met[f"{clock}_cycles_per_s"]))
        table.add_row(f"bare ring, {clock}'s pattern [cycles/s]", f"{d['ring']['cycles_per_s']:.0f}",
                      f"ring / cell <= {goals['ring_ratio_max']:g} (is {d['ring_over_cell']:.2f})",
                      str(met[f"{clock}_ring_ratio_max"]))
        pairs_of_clock = d.get("pairs", [])
        if len(pairs_of_clock) > 1:
            table.add_row(f"{clock}: every pair, ring / cell", ", ".join(
                f"{p['ring_cycles_per_s']:.0f} / {p['cycles_per_s']:.0f} = {p['ring_over_cell']:.2f}"
                for p in pairs_of_clock), "median taken", "")
        for role, cpu in d["cpu_us_per_cycle"].items():
            table.add_row(f"{clock}: CPU per cycle, {role} [us]", f"{cpu:.0f} (own work alone: {own[role]:.0f})",
                          "", "")
    if realtime:
        r = report["realtime"]
        table.add_row(f"real time {realtime:g} s" + (f" (SCHED_FIFO {rt_priority})" if rt_priority else "")
                      + ": late share", f"{100 * r['late_share']:.2f} %",
                      f"<= {100 * goals['late_share_max']:.1f} %", str(met["late_share_max"]))
        table.add_row("real time: safe-hold trips", ", ".join(r["safe_hold_trips"]) or "none", "none", "")
    console.print(table)
    console.print(f"report: {folder / 'loop.json'}, {folder / 'loop.png'}")


@bench_app.command("protocol")
def bench_protocol_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Encoding and decoding cost per message of the wire protocol, every kind."""
    from clients.bench.protocol import bench_protocol

    report = bench_protocol()
    if as_json:
        print(json.dumps(report))
        return
    table = Table(title=f"wire protocol, {report['repeats']} messages a kind")
    for col in ("kind", "bytes", "encode median [us]", "encode p99 [us]", "encode_body median [us]",
                "decode median [us]", "decode p99 [us]"):
        table.add_column(escape(col))
    for kind, r in report["kinds"].items():
        body = f"{r['encode_body_median_us']:.1f}" if "encode_body_median_us" in r else "-"
        table.add_row(kind, str(r["bytes"]), f"{r['encode_median_us']:.1f}", f"{r['encode_p99_us']:.1f}", body,
                      f"{r['decode_median_us']:.1f}", f"{r['decode_p99_us']:.1f}")
    console.print(table)


@app.command("run")
def run_cmd(
    task: Annotated[str, typer.Argument(help="rectangle, wall, frictional, hold, or a task file (.toml, "
                                             ".yaml)")] = "rectangle",
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    out: Annotated[str, typer.Option(help="folder under which the run folder is written")] = "runs",
    noise: Annotated[bool, typer.Option(help="sensor noise, bias and quantization")] = True,
    mismatch: Annotated[bool, typer.Option(help="plant differs from the controllers' models (10 % mass, "
                                                "friction)")] = True,
    seed: Annotated[int, typer.Option(help="seed of the sensors' noise", min=0)] = 0,
    seconds: Annotated[float, typer.Option(help="hold only: how long [s]", min=0.01, max=600.0)] = 3.0,
    distributed: Annotated[bool, typer.Option(help="plant, robot controllers and service as separate processes "
                                                   "over Zenoh (loopback, no router)")] = False,
    clock: Annotated[Clock, typer.Option(help="lockstep, pipelined (setpoints a tick behind, the service's cycle "
                                              "beside the plant's step) or, distributed only, realtime")]
    = Clock.LOCKSTEP,
    rt_priority: rt_priority_option("the plant and robot controllers (distributed only)") = None,
) -> None:
    """Run a task on the simulated cell, in one process or as four over Zenoh; write the run folder."""
    if rt_priority is not None and not distributed:
        fail("--rt-priority applies to the processes of a distributed run: give --distributed too")
    if task == "hold":
        _run_hold(seconds, noise, as_json)
        return
    if distributed:
        _run_distributed(task, as_json, out, noise, mismatch, seed, clock, rt_priority)
        return
    if clock == Clock.REALTIME:
        fail("clock realtime needs --distributed (in one process there is no wall clock to keep)")
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from clients.builders import plant_config_for
    from clients.runs.in_process import InProcessCell
    from clients.runs.report import write_run
    from service.cooperation.clock import SETPOINT_LAG
    from service.cooperation.task import task_for_clock

    config, note = task_for_clock(task_config(task), clock)
    if note is not None and not as_json:
        console.print(note)
    # pipelined in process: the setpoints applied one tick late, as the distributed pipelined run applies them
    cell = InProcessCell(config, plant_config_for(config, noise=noise, mismatch=mismatch, seed=seed),
                         setpoint_delay=SETPOINT_LAG[clock])
    if as_json:
        result = cell.run()
    else:
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[phase]}"),
                      TimeElapsedColumn(), console=console) as progress:
            bar = progress.add_task(f"task {config.name} (simulated s)", total=cell.service.supervisor.total
                                    if cell.service.supervisor else None, phase="")

            def update(t: float, total: float, phase: str) -> None:
                progress.update(bar, completed=t, total=total, phase=phase)

            result = cell.run(progress=update)
    run_dir, summary = write_run(result, out)
    if clock != Clock.LOCKSTEP:
        summary["clock"] = clock
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    if as_json:
        print(json.dumps(summary))
    else:
        print_summary(summary)
    exit_if_stopped(summary)


def _run_distributed(task: str, as_json: bool, out: str, noise: bool, mismatch: bool, seed: int, clock: Clock,
                     rt_priority: int | None = None) -> None:

    from clients.runs.distributed import LaunchError, run_distributed
    from clients.runs.report import new_run_dir, write_run

    config = task_config(task)
    if not as_json:
        from service.cooperation.task import task_for_clock

        note = task_for_clock(config, clock)[1]
        if note is not None:
            console.print(f"{note}: the service lowers it")
    folder = new_run_dir(out, f"{config.name}-distributed")
    try:
        if as_json:
            result, processes = run_distributed(config, folder / "processes", clock, noise, mismatch, seed,
                                                rt_priority=rt_priority)
        else:
            with console.status(f"task {config.name} on four processes ({clock})...") as status:
                result, processes = run_distributed(
                    config, folder / "processes", clock, noise, mismatch, seed,
                    progress=lambda t, phase: status.update(f"task {config.name}, {clock}: t = {t:.2f} s, {phase}"),
                    rt_priority=rt_priority)
    except LaunchError as err:
        fail(str(err))
    except KeyboardInterrupt:
        fail(f"interrupted: the cell was stopped in order (service, robot controllers, plant); logs in {folder}")
    run_dir, summary = write_run(result, out, folder)
    summary["distributed"] = {"clock": clock, "wall_s": processes["wall_s"], "plant": processes["plant"],
                              "service_loop": processes["service_loop"], "exit_codes": processes["exit_codes"],
                              "failure": processes["failure"], "missing": processes["missing"]}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    if as_json:
        print(json.dumps(summary))
    else:
        print_summary(summary)
        p = processes["plant"]
        if p and processes["service_loop"]:
            console.print(f"distributed ({clock}): {processes['wall_s']:.1f} s of wall time, "
                          f"{processes['service_loop']['cycles_per_s']:.0f} cycles/s over the task "
                          f"({p['loop']['cycles_per_s']:.0f} at the plant, to its stop); misses {p['misses']}, "
                          f"late {p['late']}")
    for warning in distributed_warnings(processes["plant"], clock, summary["cycles"]) if processes["plant"] else ():
        print(f"tandem: warning: {warning}", file=sys.stderr)
    for line in processes["missing"]:
        print(f"tandem: missing from the record: {line}", file=sys.stderr)
    if processes["failure"]:
        print(f"tandem: the cell failed: {processes['failure']} (what survived is in {run_dir})", file=sys.stderr)
        raise typer.Exit(code=CELL_FAILED_EXIT)
    exit_if_stopped(summary)


def distributed_warnings(plant: dict, clock: Clock, task_ticks: int) -> list[str]:
    """What a distributed run's plant report says the run was not: lockstep-exact, or on time, or whole (an
    arm held by its drives before the task's last tick, `task_ticks`)."""
    warnings = []
    misses = sum(plant.get("misses", {}).values())
    if misses and clock != Clock.REALTIME:
        warnings.append(f"the plant's deadline passed {misses} times ({plant['misses']}): those ticks applied an "
                        "arm's older torques, so this run is not the in-process run tick for tick")
    late = {arm: share for arm, share in plant.get("late_share", {}).items() if share > 0.001}
    if late:
        warnings.append("torques late on more than 0.1 % of the ticks: " +
                        ", ".join(f"{arm} {share:.2%}" for arm, share in late.items()))
    for arm, held in plant.get("braked", {}).items():
        if held["tick"] < task_ticks:  # (at the end the launcher stops the controllers: every arm is held)
            warnings.append(f"the {arm}'s drives held it from tick {held['tick']}: {held['reason']}")
    return warnings


stability_app = typer.Typer(no_args_is_help=True, help="Stability of the target impedance (the paper's section 4).")
app.add_typer(stability_app, name="stability")


def parse_positive(name: str, word: str) -> float:
    """A finite number > 0 from the command line, or one line and exit status 2."""
    try:
        value = float(word)
    except ValueError:
        fail(f"{name} must be a number, got {word!r}")
    if not math.isfinite(value) or value <= 0:
        fail(f"{name} must be a finite number > 0, got {word!r}")
    return value


@stability_app.command("region")
def stability_region(
    T: Annotated[str, typer.Option("--T", help="control period [s]")] = "0.001",
    xi: Annotated[str, typer.Option("--xi", help="damping ratio")] = "1.0",
    delay: Annotated[int | None, typer.Option(help="extra loop delay of the sampled model [periods]; default: measured",
                                              min=0, max=20)] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """The largest stable omega_n [rad/s] by each method, for one T and xi."""
    from service.stability import LOOP_DELAY, omega_max

    period, damping = parse_positive("T", T), parse_positive("xi", xi)
    bounds = omega_max(damping, period, LOOP_DELAY if delay is None else delay)
    if as_json:
        print(json.dumps({"T": period, "xi": damping, "omega_max": bounds}))
        return
    table = Table(title=f"largest stable omega_n, T = {period * 1e3:g} ms, xi = {damping:g}")
    table.add_column("method")
    table.add_column(escape("omega_max [rad/s]"))
    for method, value in bounds.items():
        table.add_row(method, f"{value:.2f}")
    console.print(table)


@stability_app.command("plot")
def stability_plot(
    T: Annotated[list[str] | None, typer.Option("--T", help="control periods [s]; repeat the option")] = None,
    out: Annotated[str, typer.Option(help="the figure's file")] = "stability_regions.png",
    delay: Annotated[int | None, typer.Option(help="extra loop delay of the sampled model [periods]; default: measured",
                                              min=0, max=20)] = None,
) -> None:
    """Write the regions in the (omega_n, xi) plane, every method overlaid, one panel per T."""
    from service.stability import LOOP_DELAY, plot_regions

    periods = [parse_positive("T", t) for t in (T or ["0.001", "0.002", "0.005", "0.008"])]
    plot_regions(periods, out, LOOP_DELAY if delay is None else delay)
    console.print(f"wrote {out}")


@stability_app.command("choose")
def stability_choose(
    T: Annotated[str, typer.Option("--T", help="control period [s]")] = "0.001",
    mass: Annotated[str, typer.Option("--mass", help="target mass M^d [kg]")] = "10.0",
    xi: Annotated[str, typer.Option("--xi", help="damping ratio")] = "1.0",
    margin: Annotated[str, typer.Option("--margin", help="omega_n as this share of the largest stable")] = "0.5",
    delay: Annotated[int | None, typer.Option(help="extra loop delay of the sampled model [periods]; default: measured",
                                              min=0, max=20)] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    as_toml: Annotated[bool, typer.Option("--toml", help="print an [impedance] table for a task file")] = False,
) -> None:
    """Target impedance M, B, K for a position direction, inside the sampled loop's region with a margin."""
    from service.stability import choose_parameters

    share = parse_positive("margin", margin)
    if share >= 1.0:
        fail(f"margin must be below 1, got {margin!r}")
    from service.stability import LOOP_DELAY

    chosen = choose_parameters(parse_positive("mass", mass), parse_positive("T", T), parse_positive("xi", xi),
                               share, LOOP_DELAY if delay is None else delay)
    if as_json:
        print(json.dumps(chosen))
        return
    if as_toml:
        # translations get the chosen values; rotations keep the task's defaults (a different mass scale)
        from service.cooperation.task import Impedance

        rot = Impedance()
        m, b, k = chosen["M"], chosen["B"], chosen["K"]
        print(f"# tandem stability choose: omega_n {chosen['omega_n']:.6g} rad/s, xi {chosen['xi']:g}, "
              f"T {chosen['T']:g} s, margin {chosen['margin']:g}")
        print("[impedance]")
        print(f"mass = [{m!r}, {m!r}, {m!r}, {', '.join(repr(v) for v in rot.mass[3:])}]")
        print(f"damping = [{b!r}, {b!r}, {b!r}, {', '.join(repr(v) for v in rot.damping[3:])}]")
        print(f"stiffness = [{k!r}, {k!r}, {k!r}, {', '.join(repr(v) for v in rot.stiffness[3:])}]")
        return
    table = Table(title="chosen target impedance (position direction)")
    table.add_column("quantity")
    table.add_column("value")
    for key, unit in (("omega_n", "rad/s"), ("xi", ""), ("M", "kg"), ("B", "N s/m"), ("K", "N/m"),
                      ("omega_max", "rad/s")):
        table.add_row(escape(f"{key} [{unit}]" if unit else key), f"{chosen[key]:.4g}")
    console.print(table)


@stability_app.command("validate")
def stability_validate(
    out: Annotated[str, typer.Option(help="folder for the report (JSON and figure)")] = "runs/stability",
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Closed-loop check at T = 1 and 2 ms: 0.9 x the predicted boundary settles, 1.1 x does not."""
    from pathlib import Path

    from clients.checks.stability import validation_report

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    with console.status("running the closed loop at 0.9 and 1.1 times the predicted boundary..."):
        runs = validation_report(path=str(folder / "validation.png"))
    summary = [{k: v for k, v in r.items() if k not in ("t", "error_mm")} for r in runs]
    (folder / "validation.json").write_text(json.dumps(summary, indent=2))
    if as_json:
        print(json.dumps({"runs": summary, "figure": str(folder / "validation.png")}))
        return
    table = Table(title="closed-loop validation of the sampled model's boundary (xi = 1)")
    for col in ("T [ms]", "factor", "omega_n [rad/s]", "growth", "verdict"):
        table.add_column(escape(col))
    for r in summary:
        table.add_row(f"{r['T'] * 1e3:g}", f"{r['factor']:g}", f"{r['omega_n']:.1f}", f"{r['growth']:.3g}",
                      "settles" if r["settled"] else f"diverges ({r['stop_reason'] or 'grows'})")
    console.print(table)
    console.print(f"report: {folder / 'validation.json'}, {folder / 'validation.png'}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
