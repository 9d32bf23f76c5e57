"""The solver benchmark: every backend on the distribution QPs of the real loop and on generated ones.

Problem sets
- recorded: the distribution problems the loop posed, cycle by cycle, in a
  short rectangle run (rigid grasp) and a short frictional run (the friction
  pyramid binding), sampled every `stride` cycles;
- generated: random grasp geometries and loads for N = 2, 4, 8 arms, with
  capacity limits tight enough that some bind.

Each backend solves every problem in sequence (warm starts carry over, as in
the loop) with the QP stages forced (no fast path). Beside them, the loop's
default path on the same calls: the distributor's compiled fast path, and
the default backend's QPs where a limit binds. Times: the backends' solve time, and the wall time
of the whole distribution (building the stages, updating, solving).
"""

from __future__ import annotations

import time

import numpy as np

from clients.builders import plant_config_for
from clients.runs.in_process import InProcessCell
from models.arms import GRAVITY
from service.cooperation.task import RectanglePath, TaskConfig, builtin_task
from service.coordination.distributor import LoadDistributor
from service.recording.stats import timing_stats
from service.wire.messages import ArmState
from solvers.backends import available_backends, make_backend
from solvers.distribution import DistributionData, solve_distribution
from solvers.priority import Priority

SHIFT_US = 10.0
"""Shift of the shifted geometric mean [us]."""


def record_calls(task: TaskConfig, stride: int = 5) -> list[tuple]:
    """The load distributor's calls in a run of `task`, every `stride`-th cycle: (distributor, its arguments)."""
    cell = InProcessCell(task, plant_config_for(task))
    recorded: list[tuple] = []
    distributor = cell.service.distributor
    original = distributor.distribute
    count = [0]

    def spy(states, center, wrench, internal, priority, weights=(1.0, 1.0), secondary=False, fast=None):
        if count[0] % stride == 0 and not secondary:
            recorded.append((distributor, (list(states), center.copy(), wrench.copy(), internal.copy(), priority,
                                           weights)))
        count[0] += 1
        return original(states, center, wrench, internal, priority, weights, secondary, fast)

    distributor.distribute = spy
    cell.run()
    return recorded


def generated_calls(n_arms: int, count: int, seed: int = 0) -> list[tuple]:
    """Random grasps on a 0.1-0.3 m object, random loads, capacities 1-6 kg: some limits bind."""
    rng = np.random.default_rng(seed)
    calls = []
    for _ in range(count):
        capacities = rng.uniform(1.0, 6.0, n_arms)
        dist = LoadDistributor(list(capacities), make_backend("proxsuite"))
        angles = np.sort(rng.uniform(0, 2 * np.pi, n_arms))
        radius = rng.uniform(0.05, 0.15)
        points = np.stack([radius * np.cos(angles), radius * np.sin(angles), rng.normal(0, 0.02, n_arms)], axis=1)
        states = []
        for p in points:
            pose = np.eye(4)
            pose[:3, 3] = p
            states.append(ArmState(pose, np.zeros(6), np.zeros(6), np.eye(6), -1e3 * np.ones(6), 1e3 * np.ones(6)))
        wrench = np.r_[rng.normal(0, 5, 3) + [0, 0, rng.uniform(5, 40)], rng.normal(0, 0.3, 3)]
        internal = np.zeros(4 * (n_arms - 1))
        internal[0::4] = rng.uniform(0, 20, n_arms - 1)
        calls.append((dist, (states, points.mean(axis=0), wrench, internal, Priority.HIC_FIRST, (1.0, 1.0))))
    return calls


def problems_of(calls: list[tuple]) -> list[DistributionData]:
    """The whole QP data of each recorded call."""
    return [dist.problem(*args) for dist, args in calls]


def generated_problems(n_arms: int, count: int, seed: int = 0) -> list[DistributionData]:
    return problems_of(generated_calls(n_arms, count, seed))


LOOP_BACKEND = TaskConfig.model_fields["backend"].default
"""The loop's default backend (a task's `backend`)."""


def default_path_times(calls: list[tuple]) -> dict:
    """The loop's own path per call: its compiled fast path, and the default backend's QPs when a limit binds, on a
    distributor like the call's own, made fresh once per distributor and warmed with its first call; wall
    time per call [us], and the share that took the fast path. The recorded sets share one distributor, so
    their calls run in sequence as in the loop (as every backend's do); a generated call has a distributor
    of its own (its own capacities), so it is timed right after its warm-up on the same arguments."""
    times, fast = [], 0
    fresh_for: dict[int, LoadDistributor] = {}
    for dist, args in calls:
        if id(dist) not in fresh_for:
            fresh_for[id(dist)] = LoadDistributor(list(dist.capacity_force / GRAVITY), make_backend(LOOP_BACKEND),
                                                  dist.friction)
            fresh_for[id(dist)].distribute(*args)  # a first call warms the backend up
        fresh = fresh_for[id(dist)]
        t0 = time.perf_counter()
        _, result, _ = fresh.distribute(*args)
        times.append((time.perf_counter() - t0) * 1e6)
        fast += int(result is not None and result.fast_path)
    return {**timing_stats(times), "fast_share": fast / len(calls)}


def call_sets(stride: int = 5, generated: int = 100) -> dict[str, list[tuple]]:
    short = RectanglePath(width=0.04, height=0.03)
    frictional = builtin_task("frictional").model_copy(update={"path": short})
    sets = {
        "rectangle": record_calls(TaskConfig(path=short), stride),
        "frictional": record_calls(frictional, stride),
    }
    for n in (2, 4, 8):
        sets[f"generated_{n}_arms"] = generated_calls(n, generated, seed=n)
    return sets


def shifted_geometric_mean(values_us: np.ndarray) -> float:
    return float(np.exp(np.mean(np.log(values_us + SHIFT_US))) - SHIFT_US)


def bench_backend(name: str, problems: list[DistributionData], tolerance: str = "mid") -> dict:
    backend = make_backend(name, tolerance)
    solve, total, iterations, primal, dual = [], [], [], [], []
    failures = 0
    for data in problems:
        t0 = time.perf_counter()
        try:
            result = solve_distribution(data, backend, allow_fast_path=False)
        except Exception:
            failures += 1
            continue
        total.append((time.perf_counter() - t0) * 1e6)
        if not result.ok:
            failures += 1
        solve.append(result.solve_time_us)
        iterations.append(result.iterations)
        kkt = result.kkt()
        primal.append(max(k["primal"] for k in kkt))
        dual.append(max(k["dual"] for k in kkt))
    solve, total = np.array(solve), np.array(total)
    stats = {"backend": name, "tolerance": tolerance, "problems": len(problems), "failures": failures}
    if solve.size:
        stats.update({
            **timing_stats(solve), "sgm_us": shifted_geometric_mean(solve),
            **timing_stats(total, prefix="update_solve_"),
            "iterations_median": float(np.median(iterations)), "primal_residual_max": float(max(primal)),
            "dual_residual_max": float(max(dual)), "times_us": solve.tolist(),
        })
    return stats


def bench_solvers(backends: list[str] | None = None, tolerance: str = "mid", stride: int = 5,
                  generated: int = 100, progress=None) -> dict:
    """Every backend on every problem set, side by side."""
    calls = call_sets(stride, generated)
    sets = {name: problems_of(c) for name, c in calls.items()}
    backends = backends or available_backends()
    results = []
    for set_name, problems in sets.items():
        for name in backends:
            if progress:
                progress(f"{name} on {set_name} ({len(problems)} problems)")
            stats = bench_backend(name, problems, tolerance)
            stats["problem_set"] = set_name
            results.append(stats)
    return {
        "benchmark": "solvers",
        "tolerance": tolerance,
        "problem_sets": {k: len(v) for k, v in sets.items()},
        "default_path": {k: default_path_times(v) for k, v in calls.items()},
        "results": results,
    }


def plot_times(report: dict, path: str) -> None:
    """Box plots of solve times per backend, one panel per problem set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = list(report["problem_sets"])
    fig, axes = plt.subplots(len(sets), 1, figsize=(11, 3 * len(sets)), squeeze=False)
    for ax, set_name in zip(axes[:, 0], sets):
        rows = [r for r in report["results"] if r["problem_set"] == set_name and r.get("times_us")]
        ax.boxplot([r["times_us"] for r in rows], tick_labels=[r["backend"] for r in rows], showfliers=False)
        ax.set_yscale("log")
        ax.set(ylabel="solve [us]", title=f"{set_name}: {report['problem_sets'][set_name]} problems")
        ax.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

