"""A run's results for people and programs: the run folder with its time series, plots and summary.

run folder
    timeseries.npz   every per-cycle array (np.load(path) gives them by name)
    summary.json     the figures of the motion phase, the QP counters, the stop reason
    fig6.png         the paper's Fig. 6 panels: tracking in Y-Z, internal forces along Y and Z, external force
    estimators.png   the F_e estimators side by side on the recorded signals (with estimators.json)

Errors are true values from the simulation (not the noisy sensors), over the
motion phase.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from clients.runs.result import RunResult  # noqa: E402
from models.cell import CellConfig  # noqa: E402
from models.so3 import rotation_error  # noqa: E402
from service.cooperation.states import Phase  # noqa: E402
from service.coordination.force_estimation import make_estimator  # noqa: E402

AXES = ("x", "y", "z")


def _stats(values: np.ndarray) -> dict[str, float]:
    v = np.abs(np.asarray(values, dtype=float))
    if v.size == 0:
        return {"max": float("nan"), "rms": float("nan")}
    return {"max": float(v.max()), "rms": float(np.sqrt(np.mean(v**2)))}


def steady_window(log: dict, margin: float = 0.5) -> np.ndarray:
    """The motion phase without its first and last `margin` [s]: the steady sliding of the wall task."""
    t, move = log["t"], log["phase"] == Phase.MOVE
    if not move.any():
        return move
    start, end = t[move][0] + margin, t[move][-1] - margin
    return move & (t >= start) & (t <= end)


def _period(log: dict) -> float:
    """[s] the service's period: the shortest step of its rows (a real-time service's skip ticks)."""
    steps = np.diff(log["t"])
    return float(np.min(steps)) if len(steps) else 0.001


def _distribution_times(times_us: np.ndarray, period_s: float) -> dict:
    """The distribution's wall time a cycle [us] (posing and every stage included): median, p99, max, and
    the cycles where it alone took longer than the control period."""
    if not len(times_us):
        return {"median_us": 0.0, "p99_us": 0.0, "max_us": 0.0, "over_period": 0}
    return {"median_us": float(np.median(times_us)), "p99_us": float(np.percentile(times_us, 99)),
            "max_us": float(np.max(times_us)), "over_period": int(np.sum(times_us > period_s * 1e6))}


def grasp_truth_summary(log: dict, move: np.ndarray) -> dict:
    """Over the motion phase, from the true values: the largest travel of the box along any pad since the
    move began [mm] (a pad's slip), and the largest tangential over normal force of any claw (None for a
    welded grasp, or where no claw pushed)."""
    if not move.any() or "box_in_claw" not in log:
        return {"slip_mm": {"max": None}, "friction_ratio_max": None}
    along_pads = log["box_in_claw"][move][:, :, :2]
    slip = np.linalg.norm(along_pads - along_pads[0], axis=2).max() * 1e3
    ratios = log["friction_ratio_true"][move]
    return {"slip_mm": {"max": float(slip)},
            "friction_ratio_max": float(np.nanmax(ratios)) if np.isfinite(ratios).any() else None}


def summarize(result: RunResult, run_dir: str | None) -> dict:
    """The summary of the issue's JSON form, from the motion phase's true values."""
    log = result.log
    move = log["phase"] == Phase.MOVE
    err = (log["true_position"] - log["ref_position"])[move] * 1e3
    rot = np.linalg.norm(log["ref_rotation_error"][move], axis=1) * 1e3
    internal = (log["squeeze_true"] - log["squeeze_desired"])[move]
    position_axes = [i for i in range(3) if result.task.selection[i] == 1]
    summary = {
        "task": result.task.name,
        "cycles": int(result.cycles),
        "grasp": result.task.grasp,
        "mu": CellConfig().pad_friction if result.task.grasp == "frictional" else None,  # a weld has none
        **grasp_truth_summary(log, move),
        # force-controlled axes have no position target: their entry is null
        "position_error_mm": {axis: (_stats(err[:, i]) if i in position_axes else None) for i, axis in enumerate(AXES)},
        "orientation_error_mrad": _stats(rot),
        "internal_force_error_N": _stats(internal),
        "qp": {
            "solves": int(result.qp_solves),
            "failures": int(result.qp_failures),
            "fallbacks": int(result.qp_fallbacks),
            "fast_path": int(result.qp_fast),
            **_distribution_times(log["qp_time_us"], _period(log)),
            "max_iterations": int(np.max(log["qp_iterations"])) if len(log["qp_iterations"]) else 0,
        },
        "stop_reason": result.stop_reason,
        "torque_saturated_cycles": [int(c) for c in result.saturated_cycles],
        "run_dir": run_dir,
    }
    if result.task.environment == "contact":
        steady = steady_window(log)
        normal = np.array(result.task.wall.normal)
        desired = log["env_command"][steady][:, :3] @ normal
        summary["external_force_error_N"] = _stats(log["env_true"][steady] - desired)
    return summary


def compare_estimators(result: RunResult, kinds=("eq5", "eq6", "filtered", "observer")) -> dict:
    """Each F_e estimator replayed on the recorded object signals, against the true wall force.

    Free space: the truth is zero. Figures over the motion phase: force error
    along world z [N] (max, rms).
    """
    log = result.log
    period = _period(log)
    dt = np.concatenate([[period], np.diff(log["t"])])  # a real-time service's rows are uneven where it skipped ticks
    from models.box import BoxSpec

    box = BoxSpec()
    wall = result.task.wall
    truth_z = log["env_true"] * wall.normal[2] if wall is not None else np.zeros(len(log["t"]))
    rot0 = log["measured_rotation"][0]
    pose6 = np.array([np.concatenate([pos, rotation_error(rot, rot0)])
                      for pos, rot in zip(log["measured_position"], log["measured_rotation"])]).reshape(-1, 6)
    out, series = {}, {}
    for kind in kinds:
        est = make_estimator(kind, period, box.mass, np.diag(box.inertia))
        values = est.replay(pose6, log["measured_twist"], log["measured_rotation"], log["measured_object_wrench"],
                            dt)[:, 2]
        series[kind] = values
        move = log["phase"] == Phase.MOVE
        out[kind] = _stats((values - truth_z)[move])
    return {"force_z_error_N": out, "series": series, "truth": truth_z}


def new_run_dir(root: str | Path, base: str) -> Path:
    """A new, empty folder under `root` named `base`-<date>-<time>, with -2, -3 ... added when two runs start
    in one second; made here, so no other run writes into it."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    stem = f"{base}-{time.strftime('%Y%m%d-%H%M%S')}"
    for n in range(1, 10_000):
        candidate = root / (stem if n == 1 else f"{stem}-{n}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        return candidate
    raise FileExistsError(f"{root}: every run folder named {stem}-N is taken")


def write_run(result: RunResult, root: str | Path = "runs", run_dir: Path | None = None) -> tuple[Path, dict]:
    """Write the run's files into `run_dir` (a new folder under `root` when None); its path and the summary."""
    run_dir = new_run_dir(root, result.task.name) if run_dir is None else Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    log = result.log
    np.savez_compressed(run_dir / "timeseries.npz", **{k: v for k, v in log.items()})
    summary = summarize(result, str(run_dir))
    estimators = compare_estimators(result)
    summary["estimators_force_z_error_N"] = estimators["force_z_error_N"]
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_fig6(result, run_dir / "fig6.png")
    plot_estimators(result, estimators, run_dir / "estimators.png")
    return run_dir, summary


def _arm_internal(log: dict, key: str) -> np.ndarray:
    """Per-arm internal force (n_cycles, 2, 3): each grasp force minus its equal share of the total."""
    forces = log[key][:, :, :3]
    return forces - forces.mean(axis=1, keepdims=True)


def plot_fig6(result: RunResult, path: Path) -> None:
    """The paper's Fig. 6: (a) tracking in Y-Z, internal forces per arm along Y and Z, (e) external force along Z."""
    log = result.log
    t = log["t"]
    fig, axes = plt.subplots(3, 2, figsize=(12, 11))
    ax = axes[0, 0]
    ax.plot(log["ref_position"][:, 1] * 1e3, log["ref_position"][:, 2] * 1e3, "k--", label="desired")
    ax.plot(log["true_position"][:, 1] * 1e3, log["true_position"][:, 2] * 1e3, "C0", label="actual (true)")
    ax.set(xlabel="y [mm]", ylabel="z [mm]", title="(a) object tracking in the Y-Z plane")
    ax.axis("equal")
    ax.legend()
    ax = axes[0, 1]
    move = log["phase"] == Phase.MOVE
    err = (log["true_position"] - log["ref_position"]) * 1e3
    ax.plot(t, err[:, 1], label="y")
    ax.plot(t, err[:, 2], label="z")
    ax.plot(t, err[:, 0], label="x", alpha=0.6)
    if move.any():
        ax.axvspan(t[move][0], t[move][-1], color="0.9", zorder=-1)
    ax.set(xlabel="t [s]", ylabel="error [mm]", title="object position error (true - desired; grey: motion)")
    ax.legend()
    names = ["SV3X", "UP6"]
    measured = _arm_internal(log, "grasp_measured")
    true = _arm_internal(log, "grasp_true")
    command = _arm_internal(log, "grasp_command")
    for col, (axis, label) in enumerate(((1, "y"), (2, "z"))):
        ax = axes[1, col]
        for k in range(2):
            ax.plot(t, measured[:, k, axis], f"C{k}", alpha=0.5, lw=0.7, label=f"{names[k]} measured")
            ax.plot(t, true[:, k, axis], f"C{k}", lw=1.2, label=f"{names[k]} true")
            ax.plot(t, command[:, k, axis], f"C{k}--", lw=1.0, label=f"{names[k]} commanded")
        ax.set(xlabel="t [s]", ylabel="[N]", title=f"internal force along {label} (each arm)")
        ax.legend(fontsize=7)
    ax = axes[2, 0]
    ax.plot(t, log["squeeze_desired"], "k--", label="desired")
    ax.plot(t, log["squeeze_measured"], "C1", alpha=0.6, lw=0.7, label="measured")
    ax.plot(t, log["squeeze_true"], "C0", label="true")
    ax.set(xlabel="t [s]", ylabel="[N]", title="squeeze (internal force along the grasp line, x)")
    ax.legend()
    ax = axes[2, 1]
    env_true = log["env_true"] * (result.task.wall.normal[2] if result.task.wall is not None else 0.0)
    ax.plot(t, log["env_command"][:, 2], "k--", label="commanded F_d")
    ax.plot(t, log["env_estimate"][:, 2], "C1", alpha=0.7, lw=0.8, label=f"estimate ({result.task.estimator})")
    ax.plot(t, env_true, "C0", label="true")
    ax.set(xlabel="t [s]", ylabel="[N]", title="(e) external force on the object along z")
    ax.legend()
    fig.suptitle(f"tandem: task {result.task.name}", fontsize=13)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_estimators(result: RunResult, estimators: dict, path: Path) -> None:
    """The F_e estimators' z component against the truth."""
    t = result.log["t"]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for kind, values in estimators["series"].items():
        stats = estimators["force_z_error_N"][kind]
        ax.plot(t, values, lw=0.7, alpha=0.8, label=f"{kind} (rms err {stats['rms']:.3f} N)")
    ax.plot(t, estimators["truth"], "k", lw=1.5, label="true")
    ax.set(xlabel="t [s]", ylabel="F_e,z [N]",
           title="environment force estimates: eq. (5), eq. (6), filtered, observer")
    ax.set_ylim(np.percentile(np.concatenate(list(estimators["series"].values())), [0.5, 99.5]) + np.array([-1, 1]))
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
