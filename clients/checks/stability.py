"""The stability analysis checked in closed loop: impedance just inside and just outside the predicted boundary.

For a control period T, the HIC's position-direction impedance is set to
omega_n = factor * (the sampled model's largest stable omega_n, with the
loop's delay) at xi = 1, and the in-process loop (exact sensors, nominal
models) moves the box 2 mm along y and lets it settle. The robots take the
raw joint velocities (velocity_cutoff 0): the sensors are exact here, and the
analysis is of the loop without the velocity filter's lag. Growth is the error's
late amplitude over its middle amplitude: well below 1 settles, above 1 does
not (or the supervisor stops the run).
"""

from __future__ import annotations

import numpy as np

from clients.plant.plant import PlantConfig
from clients.plant.sensors import SensorConfig
from clients.runs.in_process import InProcessCell
from models.cell import CellConfig
from service.cooperation.task import Gains, Impedance, Limits, Phases, TaskConfig, WaypointPath
from service.stability import LOOP_DELAY, omega_max_by


def validate(T: float, factor: float, xi: float = 1.0, mass: float = 10.0, delay_steps: int = LOOP_DELAY) -> dict:
    """One closed-loop run at factor x the predicted boundary; its growth ratio and verdict."""
    bound = omega_max_by("discrete", xi, T, delay_steps)
    w = factor * bound
    rot = (0.2,) * 3
    impedance = Impedance(mass=(mass,) * 3 + rot, damping=(2 * xi * w * mass,) * 3 + (12.0,) * 3,
                          stiffness=(w * w * mass,) * 3 + (180.0,) * 3)
    task = TaskConfig(
        name=f"stability-T{T * 1e3:g}ms-x{factor:g}", impedance=impedance,
        path=WaypointPath(points=[(0.3, 0.002, 0.0)]),
        phases=Phases(hold=0.05, squeeze=0.05, settle=0.3, final_hold=0.05),
        limits=Limits(position_error=0.05, internal_force_error=200.0, orientation_error=1.0),
        gains=Gains(velocity_cutoff=0.0),
    )
    substeps = max(1, int(round(T / 0.001)))
    plant = PlantConfig(control_period=T, physics_timestep=T / substeps, cell=CellConfig(),
                        sensors=SensorConfig.exact())
    result = InProcessCell(task, plant).run()
    log = result.log
    error = (log["measured_position"] - log["ref_position"])[:, 1]
    n = len(error)
    middle = float(np.abs(error[n // 2 : 3 * n // 4]).max())
    late = float(np.abs(error[3 * n // 4 :]).max())
    growth = late / max(middle, 1e-12)
    settled = result.stop_reason is None and growth < 1.0
    return {"T": T, "factor": factor, "omega_n": w, "omega_max_predicted": bound, "delay_steps": delay_steps,
            "growth": growth, "late_error_mm": late * 1e3, "stop_reason": result.stop_reason, "settled": settled,
            "t": log["t"].tolist(), "error_mm": (error * 1e3).tolist()}


def validation_report(periods=(0.001, 0.002), factors=(0.9, 1.1), path: str | None = None) -> list[dict]:
    """Every (T, factor) run; with `path`, a figure of the error time series, inside beside outside."""
    runs = [validate(T, f) for T in periods for f in factors]
    if path is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(periods), figsize=(6 * len(periods), 4), squeeze=False)
        for ax, T in zip(axes[0], periods):
            for run in (r for r in runs if r["T"] == T):
                verdict = "settles" if run["settled"] else "diverges"
                label = f"{run['factor']:g} x omega_max = {run['omega_n']:.0f} rad/s: {verdict}"
                ax.plot(run["t"], run["error_mm"], label=label)
            ax.set(xlabel="t [s]", ylabel="object error y [mm]", title=f"T = {T * 1e3:g} ms, xi = 1",
                   ylim=(-0.05, 0.05))
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return runs
