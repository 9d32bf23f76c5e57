"""`tandem bench loop`: the closed loop's rate, in one process and as four processes over Zenoh.

- in process: the plant, two robot controllers and the service by direct
  calls, cycles per second of wall time (no logging);
- service side for N arms: the coordination cycle alone for N = 2..8 arms
  gripping a box around its vertical axis, each arm following its setpoint
  exactly (no plant), cost per cycle;
- distributed (lockstep, then pipelined): the real cell on four processes,
  cycles per second at the plant and each process's CPU time per cycle,
  each beside the bare ring of its pattern (clients/bench/ring.py: the same
  processes, keys and message sizes, no computation) run just before it, in
  several such pairs (the host's load moves the ring by 5-10 % between runs:
  the pair of the median ratio is the clock's figure, every pair is kept), and
  the processes' own work (node_work: their message handling in one process,
  no Zenoh);
- real time: the cell stepping at 1 kHz of wall time for a given time: the
  share of late cycles, latency per hop, safe-hold trips.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from clients.builders import plant_config_for
from clients.runs.distributed import DistributedCell, follow, free_ports
from clients.runs.in_process import InProcessCell
from clients.runs.records import merge_records
from clients.runs.report import summarize
from models.box import BoxSpec
from models.errors import TandemError
from service.cooperation.clock import SETPOINT_LAG, Clock
from service.cooperation.task import Phases, RectanglePath, TaskConfig, WaypointPath
from service.coordination.coordinator import CoordinationService
from service.wire.messages import ArmState

PLANT_CLOCKED = (Clock.LOCKSTEP, Clock.PIPELINED)
"""The clocks with the plant as clock, whose rate is the cell's (real time is held to 1 kHz)."""
GOALS = {"in_process_cycles_per_s": 5000.0, "distributed_cycles_per_s": 1000.0, "ring_ratio_max": 2.0,
         "late_share_max": 0.001}
"""The issues' goals: in-process >= 5x real time; with the plant as clock (each of PLANT_CLOCKED) >= real time and
<= 2x the bare ring of the same pattern; late <= 0.1 %."""

SHORT = TaskConfig(name="bench", path=RectanglePath(width=0.06, height=0.04),
                   phases=Phases(hold=0.05, squeeze=0.1, settle=0.05, final_hold=0.05))


def in_process_rate(task: TaskConfig = SHORT) -> dict:
    """Cycles per second of the in-process loop, nothing but plant, controllers and service."""
    cell = InProcessCell(task, plant_config_for(task))
    plant, robots, service = cell.plant, cell.robots, cell.service
    frame = plant.reset()
    states = [r.state(frame) for r in robots]
    service.start(states)
    cycles = 0
    start = time.perf_counter()
    while not service.done:
        setpoints, _ = service.cycle(states)
        frame = plant.step(np.array([r.command(sp) for r, sp in zip(robots, setpoints)]))
        states = [r.state(frame) for r in robots]
        cycles += 1
    wall = time.perf_counter() - start
    return {"cycles": cycles, "wall_s": wall, "cycles_per_s": cycles / wall}


def node_work(task: TaskConfig = SHORT) -> dict:
    """The four processes' own work per lockstep cycle [us of wall time], all in this one process with no
    Zenoh: every message encoded, decoded and handled by the nodes' own code (the plant recording, as in the
    distributed run). Beside the distributed run's CPU per cycle, what is left over is the transport and
    what four processes on two cores cost each other (caches evicted between messages)."""
    from clients.plant.node import PlantNodeConfig, PlantProcess
    from clients.robot.node import RobotNodeConfig, RobotProcess
    from service.network.node import ServeConfig, ServiceProcess
    from service.network.transport import MemoryPublisher

    with tempfile.TemporaryDirectory() as folder:
        plant = PlantProcess(PlantNodeConfig(task=task, record=Path(folder)))
        robots = [RobotProcess(RobotNodeConfig(task=task, arm=a)) for a in plant.arms]
        service = ServiceProcess(ServeConfig(task=task, autostart=True, record=Path(folder)))
        frames, setpoints = [MemoryPublisher() for _ in robots], [MemoryPublisher() for _ in robots]
        clock = time.perf_counter_ns
        spent = {"plant": [], **{f"robot/{a}": [] for a in plant.arms}, "service": []}
        while not service.service.done:
            a = clock()
            plant.publish_frame(frames)
            t_plant = clock() - a
            states, torques, t_robot = [], [], []
            for k, robot in enumerate(robots):
                a = clock()
                state, _ = robot.on_sensors(frames[k].sent.pop(), None)
                states.append(state)
                t_robot.append(clock() - a)
            a = clock()
            for k, message in enumerate(states):
                service.on_state(k, message, None)
            if not service.ready():
                raise RuntimeError(f"node work: the service lacks states at tick {plant.frame.tick}")
            service.cycle(setpoints)
            t_service = clock() - a
            if service.service.done:
                break
            for k, robot in enumerate(robots):
                a = clock()
                torques.append(robot.on_setpoint(setpoints[k].sent.pop(), None))
                t_robot[k] += clock() - a
            a = clock()
            for k, message in enumerate(torques):
                plant.on_torques(k, message, None)
            if not plant.complete():
                raise RuntimeError(f"node work: the plant lacks torques at tick {plant.frame.tick}")
            plant.step()
            spent["plant"].append(t_plant + clock() - a)
            for arm, t in zip(plant.arms, t_robot):
                spent[f"robot/{arm}"].append(t)
            spent["service"].append(t_service)
    return {"cycles": len(spent["plant"]),
            "median_us_per_cycle": {role: float(np.median(ns)) / 1e3 for role, ns in spent.items()}}


def ring_grasps(n: int, box: BoxSpec) -> list[np.ndarray]:
    """n grasp frames on a circle around the box's vertical axis, each z axis pointing at the centre."""
    frames = []
    for k in range(n):
        angle = 2.0 * np.pi * k / n
        inward = -np.array([np.cos(angle), np.sin(angle), 0.0])
        y = np.array([0.0, 0.0, 1.0])
        x = np.cross(y, inward)
        pose = np.eye(4)
        pose[:3, :3] = np.column_stack([x, y, inward])
        pose[:3, 3] = -inward * box.half
        frames.append(pose)
    return frames


def service_scaling(arms=(2, 3, 4, 6, 8), cycles: int = 1500) -> list[dict]:
    """The coordination cycle's cost for N arms (median, p99 [us]) in the move phase of a path that stays put.

    No plant: the arms stand where the grasps are and their sensors read the commanded grasp wrenches,
    so the internal-force loop settles and every block of the cycle runs as it does on the cell.
    """
    box = BoxSpec()
    out = []
    for n in arms:
        task = TaskConfig(path=WaypointPath(points=[(30.0, 0.0, 0.0)]), phases=Phases(hold=0.0, squeeze=0.1))
        grasps = ring_grasps(n, box)
        service = CoordinationService(task, box, grasps, [3.0 + 3.0 * (k % 2) for k in range(n)], 0.001)
        world_T_box = np.eye(4)
        world_T_box[:3, 3] = (0.0, 0.0, 0.42)
        share = box.mass * 9.81 / n
        states = [ArmState(world_T_box @ g, np.zeros(6), np.r_[0.0, 0.0, share, 0.0, 0.0, 0.0], np.eye(6),
                           -1e3 * np.ones(6), 1e3 * np.ones(6)) for g in grasps]
        service.start(states)
        times = []
        for i in range(cycles):
            states = [s._replace(wire=s.wire_body()) for s in states]  # as a controller's graph gives them: untimed
            t0 = time.perf_counter_ns()
            setpoints, _ = service.cycle(states)
            times.append(time.perf_counter_ns() - t0)
            states = [ArmState(s.pose, s.twist, sp.wrench, s.torque_map, s.torque_low, s.torque_high)
                      for sp, s in zip(setpoints, states)]
        us = np.array(times[100:]) / 1e3
        counters = service.distributor.counters
        out.append({"arms": n, "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
                    "qp_fast_path_share": counters.fast / max(1, counters.solves)})
    return out


def bare_ring(cycles: int = 5000, lag: int = 0) -> dict:
    """The bare ring's rate on four processes (clients/bench/ring.py); lag 1: the pipelined clock's pattern."""
    roles = ["plant", "robot/sv3x", "robot/up6", "service"]
    endpoints = {r: f"tcp/127.0.0.1:{p}" for r, p in zip(roles, free_ports(len(roles)))}
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "ring.json"
        cell = f"ring{time.time_ns()}"  # once: named per process, a second boundary between launches split the ring
        procs = [subprocess.Popen([sys.executable, "-m", "clients.bench.ring", r, cell, str(cycles), str(lag),
                                   str(out), endpoints[r], *(endpoints[o] for o in roles if o != r)])
                 for r in roles]
        try:
            procs[0].wait(timeout=600)
            for p in procs[1:]:
                p.wait(timeout=30)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
        if procs[0].returncode != 0:
            raise RuntimeError(f"the ring's plant process failed (code {procs[0].returncode})")
        return json.loads(out.read_text())


def _process_reports(folder: Path) -> dict:
    reports = {"plant": json.loads((folder / "plant.json").read_text())}
    for path in folder.glob("robot-*.json"):
        reports[path.stem.replace("-", "/")] = json.loads(path.read_text())
    reports["service"] = json.loads((folder / "service.json").read_text())
    return reports


def distributed_rate(task: TaskConfig = SHORT, progress=None, clock: Clock = Clock.LOCKSTEP) -> dict:
    """The cell on four processes with the plant as clock (lockstep or pipelined): cycles/s over the task (the
    service's first to last cycle; every one of them a tick of the plant), CPU time per cycle of each
    process, latency per hop."""
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        cell = DistributedCell(task, folder, clock=clock)
        with cell:
            with cell.session() as session:
                follow(cell, session, 1800.0, progress)
            cell.stop()
        reports = _process_reports(folder)
    plant, service = reports["plant"], reports["service"]
    return {
        # the task's cycles, first to last: the plant's own count runs on through the shutdown (the arms wait
        # hold_after for a setpoint, then hold, until the launcher stops the plant)
        "cycles_per_s": service["loop"]["cycles_per_s"], "cycles": service["loop"]["cycles"],
        "plant_cycles_per_s": plant["loop"]["cycles_per_s"], "plant_cycles": plant["loop"]["cycles"],
        "misses": plant["misses"],
        "cpu_us_per_cycle": {role: r["loop"]["cpu_us_per_cycle"] for role, r in reports.items() if "loop" in r},
        "main_thread_cpu_us_per_cycle": {role: r["loop"]["main_thread_cpu_us_per_cycle"] for role, r in
                                         reports.items() if "loop" in r},
        "hop_latency_us": _hops(reports),
    }


def _hops(reports: dict) -> dict:
    hops = {"robot->plant (torques)": reports["plant"]["torque_latency_us"],
            "robot->service (state)": reports["service"].get("state_latency_us")}
    for role, r in reports.items():
        if role.startswith("robot/"):
            hops[f"plant->{role} (sensors)"] = r["sensor_latency_us"]
            hops[f"service->{role} (setpoint)"] = r["setpoint_latency_us"]
    return {k: v for k, v in hops.items() if v is not None}


def realtime_run(seconds: float, progress=None, rt_priority: int | None = None) -> dict:
    """The cell at 1 kHz of wall time for `seconds`: late share, latency per hop, safe-hold trips.
    rt_priority: the plant and robot controllers under SCHED_FIFO at this priority (None: ordinary)."""
    laps = 1
    task = TaskConfig(name="realtime", path=RectanglePath(laps=laps))
    while _duration(task) < seconds + 1.0 and laps < 20:
        laps += 1
        task = TaskConfig(name="realtime", path=RectanglePath(laps=laps))
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        cell = DistributedCell(task, folder, clock=Clock.REALTIME, extra={"plant": ["--max-seconds", str(seconds)]},
                               rt_priority=rt_priority)
        with cell:
            plant = cell.children["plant"].process
            deadline = time.monotonic() + seconds + 120.0
            while plant.poll() is None and time.monotonic() < deadline:
                time.sleep(0.2)
                if progress is not None:
                    progress(f"real time, {seconds:g} s")
            cell.stop()
        reports = _process_reports(folder)
        try:  # the true errors at the ticks the service cycled
            summary = summarize(merge_records(folder, task), None)
        except (TandemError, OSError, KeyError, ValueError) as err:
            summary = {"internal_force_error_N": None, "position_error_mm": None, "error": str(err)}
    plant = reports["plant"]
    ticks = max(1, plant["tick"])
    late = sum(plant["late"].values())
    robots = {role: r for role, r in reports.items() if role.startswith("robot/")}
    # a trip is a hold that began while frames kept coming; every robot holds once the plant has stopped
    holds = [role for role, r in robots.items() if r.get("hold_tick") is not None and r["hold_tick"] < r["tick"]]
    return {
        "seconds": seconds, "rt_priority": rt_priority, "ticks": plant["tick"], "late": plant["late"],
        "overruns": plant["overruns"],
        "late_share": late / (ticks * len(plant["late"])), "safe_hold_trips": holds,
        "loop_latency_us": plant.get("loop_latency_us"), "hop_latency_us": _hops(reports),
        "stop_reason": reports["service"].get("stop_reason"),
        "hold_reasons": {role: r.get("hold_reason") for role, r in robots.items()},
        "service_cycles": reports["service"]["cycles"],
        "setpoint_age_ticks": {role: r.get("setpoint_age_ticks") for role, r in robots.items()},
        "internal_force_error_N": summary["internal_force_error_N"],
        "position_error_mm": summary["position_error_mm"],
        "summary_error": summary.get("error"),
    }


def _duration(task: TaskConfig) -> float:
    """The task's length [s], phases included: the supervisor's own total for the task's path."""
    from service.cooperation.supervisor import Supervisor
    from service.coordination.planner import PathPlanner, rectangle_moves

    p = task.path
    planner = PathPlanner(np.zeros(3), rectangle_moves(p.width, p.height, p.peak_speed, p.corner_blend, p.laps),
                          np.eye(3), 1.0)
    return Supervisor(task, planner.duration).total


def median_pair(runs: list[dict]) -> dict:
    """The (ring, cell) pair of the median ring / cell ratio; of an even number, the higher of the middle two."""
    if not runs:
        raise ValueError("median_pair needs at least one (ring, cell) run")
    return sorted(runs, key=lambda r: r["ring_over_cell"])[len(runs) // 2]


def bench_loop(distributed: bool = False, realtime_seconds: float = 0.0, ring_cycles: int = 5000,
               progress=None, rt_priority: int | None = None, pairs: int = 3) -> dict:
    """The loop benchmark's report (see the module's docstring); every figure measured in this one call.
    pairs: (bare ring, cell) runs back to back per clock of PLANT_CLOCKED; the median ratio's pair is the clock's
    figure."""
    if pairs < 1:
        raise ValueError(f"pairs must be a whole number >= 1, got {pairs!r}")
    say = progress or (lambda _msg: None)
    say("in-process loop")
    report = {"benchmark": "loop", "goals": GOALS, "in_process": in_process_rate()}
    say("service side for N arms")
    report["service_scaling"] = service_scaling()
    base = report["service_scaling"][0]
    report["service_scaling_per_arm_ratio"] = [
        (s["median_us"] / base["median_us"]) / (s["arms"] / base["arms"]) for s in report["service_scaling"]
    ]
    met = {"in_process_cycles_per_s": report["in_process"]["cycles_per_s"] >= GOALS["in_process_cycles_per_s"],
           "scaling_no_worse_than_linear": max(report["service_scaling_per_arm_ratio"]) <= 1.0}
    if distributed:
        say("the processes' own work in one process")
        report["node_work"] = node_work()
        report["distributed"] = {}
        for clock in PLANT_CLOCKED:  # each beside its own ring, back to back: the host's load moves across a run
            runs = []
            for k in range(1, pairs + 1):
                say(f"bare Zenoh ring, {clock} ({k} of {pairs})")
                ring = bare_ring(ring_cycles, lag=SETPOINT_LAG[clock])
                say(f"{clock} on four processes ({k} of {pairs})")
                cell = distributed_rate(clock=clock,
                                        progress=lambda t, phase, c=clock: say(f"{c}: t = {t:.2f} s, {phase}"))
                runs.append({**cell, "ring": ring, "ring_over_cell": ring["cycles_per_s"] / cell["cycles_per_s"]})
            median = median_pair(runs)
            report["distributed"][clock.value] = {**median, "pairs": [
                {"cycles_per_s": r["cycles_per_s"], "ring_cycles_per_s": r["ring"]["cycles_per_s"],
                 "ring_over_cell": r["ring_over_cell"], "cpu_us_per_cycle": sum(r["cpu_us_per_cycle"].values())}
                for r in runs]}
            met[f"{clock}_cycles_per_s"] = median["cycles_per_s"] >= GOALS["distributed_cycles_per_s"]
            met[f"{clock}_ring_ratio_max"] = median["ring_over_cell"] <= GOALS["ring_ratio_max"]
    if realtime_seconds > 0:
        say(f"real time for {realtime_seconds:g} s")
        report["realtime"] = realtime_run(realtime_seconds, progress=say, rt_priority=rt_priority)
        met["late_share_max"] = report["realtime"]["late_share"] <= GOALS["late_share_max"]
    report["goals_met"] = met
    return report


def plot_loop(report: dict, path: str) -> None:
    """Rates side by side, the service's cost against N arms, and the latency per hop (p99)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    names, rates, colors = ["in process"], [report["in_process"]["cycles_per_s"]], ["C0"]
    for clock, d in report.get("distributed", {}).items():
        names += [f"4 processes\n({clock})", f"bare ring\n({clock})"]
        rates += [d["cycles_per_s"], d["ring"]["cycles_per_s"]]
        colors += ["C1", "C2"]
    axes[0].bar(names, rates, color=colors)
    axes[0].tick_params(axis="x", labelsize=8)
    axes[0].axhline(1000.0, color="k", ls="--", lw=1, label="real time (1 kHz)")
    axes[0].set(ylabel="cycles per second of wall time", title="closed loop")
    axes[0].legend()
    scaling = report["service_scaling"]
    axes[1].plot([s["arms"] for s in scaling], [s["median_us"] for s in scaling], "o-", label="median")
    axes[1].plot([s["arms"] for s in scaling], [s["p99_us"] for s in scaling], "s--", label="p99")
    base = scaling[0]
    axes[1].plot([s["arms"] for s in scaling], [base["median_us"] * s["arms"] / base["arms"] for s in scaling], "k:",
                 label="linear from N = 2")
    axes[1].set(xlabel="arms", ylabel="[us]", title="coordination cycle against N arms")
    axes[1].legend()
    hops = report.get("distributed", {}).get("lockstep", {}).get("hop_latency_us", {})
    if hops:
        labels = list(hops)
        axes[2].barh(labels, [hops[h]["median"] for h in labels], label="median")
        axes[2].barh(labels, [hops[h]["p99"] - hops[h]["median"] for h in labels], left=[hops[h]["median"] for h in
                                                                                          labels], label="to p99")
        axes[2].set(xlabel="[us]", title="latency per hop, lockstep")
        axes[2].legend()
        axes[2].tick_params(axis="y", labelsize=7)
    else:
        axes[2].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
