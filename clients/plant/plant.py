"""The plant: the MuJoCo cell stepped one control period at a time, read through its sensors.

`Plant.step(torques)` applies each arm's joint torques for one control period
T (an integer number of physics substeps, checked when configured), and
returns the SensorFrame. The true state (box pose, true wrenches, wall force)
is available separately for logging and evaluation; controllers only see
sensor frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from clients.plant.native_step import NativeStep
from clients.plant.sensors import SensorConfig, SensorFrame, SensorModel
from models.cell import Cell, CellConfig
from models.errors import ModelError
from models.so3 import cross


class PlantConfig(BaseModel):
    """The simulated cell and how it is stepped."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    control_period: float = Field(default=0.001, gt=0.0, le=0.1, description="[s] T, one step() call")
    physics_timestep: float = Field(default=0.001, gt=0.0, le=0.01, description="[s] MuJoCo timestep")
    cell: CellConfig = CellConfig()
    sensors: SensorConfig = SensorConfig()

    @model_validator(mode="after")
    def _substeps_integer(self) -> PlantConfig:
        ratio = self.control_period / self.physics_timestep
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ValueError(
                f"physics_timestep {self.physics_timestep} s must divide control_period {self.control_period} s "
                f"a whole number of times (got {ratio:.6g} substeps); "
                f"try {self.control_period / max(1, round(ratio)):.6g} s"
            )
        return self

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return int(round(self.control_period / self.physics_timestep))


@dataclass(frozen=True)
class TrueState:
    """The simulation's exact state, for logs and evaluation only.

    box_position [m] and box_rotation (3x3) in the world; box_twist [m/s; rad/s]
    (world); wrench_sensor (n_arms, 6) exact sensor wrenches; wall_force [N]
    the wall's normal push on the box; q (n_arms, dof) the joint angles [rad].
    """

    time: float
    q: np.ndarray
    box_position: np.ndarray
    box_rotation: np.ndarray
    box_twist: np.ndarray
    wrench_sensor: np.ndarray
    wall_force: float


class Plant:
    """The MuJoCo cell with sensors. One step() is one control period."""

    def __init__(self, config: PlantConfig | None = None, native: bool = True):
        """native: step in C where it can be built and there is no wall (same numbers; False: always Python)."""
        self.config = config or PlantConfig()
        self.cell = Cell(self.config.cell)
        self.model = mujoco.MjModel.from_xml_string(self.cell.mjcf(self.config.physics_timestep))
        self.data = mujoco.MjData(self.model)
        self.n_arms = len(self.cell.specs)
        self.dof = self.cell.specs[0].dof
        m = self.model
        self.qpos_adr = np.array(
            [[m.jnt_qposadr[m.joint(f"{p}j{i}").id] for i in range(1, self.dof + 1)] for p in self.cell.prefixes]
        )
        self.dof_adr = np.array(
            [[m.jnt_dofadr[m.joint(f"{p}j{i}").id] for i in range(1, self.dof + 1)] for p in self.cell.prefixes]
        )
        self._q_flat = self.qpos_adr.ravel()
        self._check_layout()
        n, dof = self.n_arms, self.dof
        width = 2 * dof + 6
        self._raw = self.data.sensordata[: n * width].reshape(n, width)  # a view into MuJoCo's buffer
        # MuJoCo's force/torque sensors give link 6's wrench on the claw; the
        # sensor reports the claw's load on the flange: the opposite sign
        raw_sign = np.ones(width)
        raw_sign[2 * dof :] = -1.0
        self._ctrl = self.data.ctrl[: n * dof].reshape(n, dof)
        self.torque_limits = np.array([s.torque_limits for s in self.cell.specs])
        self._box_body = m.body("box").id
        box_joint = m.joint("box/free").id
        self.box_qpos_adr = m.jnt_qposadr[box_joint]
        self._box_dof = m.jnt_dofadr[box_joint]
        self._wall = self.config.cell.wall
        if self._wall is not None:
            h = self.cell.box.half
            self._corners = np.array([[sx, sy, sz] for sx in (-h, h) for sy in (-h, h) for sz in (-h, h)])
            self._wall_normal = np.array(self._wall.normal)
            self._wall_point = np.array(self._wall.point)
        self._substeps = self.config.substeps
        self._truth_views = self._views_for_truth()
        self.sensors = SensorModel(self.config.sensors, self.n_arms, self.dof, raw_sign)
        self._native = None if self._wall is not None or not native else NativeStep.build(
            self.model, self.data, n, dof, self._substeps, self.sensors.noise, self.sensors.signed_inv_step,
            self.sensors.step, self.sensors.sign, (*self._truth_views, np.zeros(1)))  # no wall: its force is 0
        self.tick = 0
        self._wall_force = 0.0
        self.reset()

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return float(self.data.time)

    def reset(self, q: Sequence[np.ndarray] | None = None) -> SensorFrame:
        """Arms at `q` (default: holding the box at its nominal pose), all at rest; sensors re-seeded."""
        mujoco.mj_resetData(self.model, self.data)
        q = self.cell.q_nominal if q is None else q
        for k in range(self.n_arms):
            self.data.qpos[self.qpos_adr[k]] = q[k]
        self.data.qpos[self.box_qpos_adr : self.box_qpos_adr + 3] = self.cell.config.box_center
        self.data.qpos[self.box_qpos_adr + 3 : self.box_qpos_adr + 7] = [1.0, 0.0, 0.0, 0.0]
        mujoco.mj_forward(self.model, self.data)
        self.tick = 0
        self._wall_force = 0.0
        if self._native is not None:  # the C step gathers it after each step; here, before the first
            self._native.truth[:] = self._gathered_truth()
        self.sensors.reset()
        return self._read()

    def step(self, torques: Sequence[np.ndarray] | np.ndarray) -> SensorFrame:
        """Apply joint torques [N m] (n_arms x dof, clipped to the limits) for one control period."""
        tau = np.asarray(torques, dtype=float)
        if tau.shape != self._ctrl.shape:
            raise ModelError(f"torques must have shape {self._ctrl.shape}, got {tau.shape}")
        if self._native is not None:
            return self._step_native(tau)
        if not np.isfinite(tau).all():  # value by value, as the C step checks
            raise ModelError("torques must be finite numbers")
        self._ctrl[...] = tau  # MuJoCo clamps each motor to its ctrlrange, the joint's torque limit
        # mj_step2 then mj_step1: the encoders (position and velocity stage) are
        # sampled at the end of the period; the force/torque sensors (acceleration
        # stage) give the wrench that acted during the period just simulated.
        for _ in range(self._substeps):
            if self._wall is not None:
                self.apply_wall()
            mujoco.mj_step2(self.model, self.data)
            mujoco.mj_step1(self.model, self.data)
        self.tick += 1
        return self._read()

    def _step_native(self, tau: np.ndarray) -> SensorFrame:
        native = self._native
        native.torques[...] = tau
        row = self.sensors.noise_row()
        if not native.step(row):
            raise ModelError("torques must be finite numbers")
        if row >= 0:
            self.sensors.advance()
        self.tick += 1
        return self.sensors.frame(self.tick, self.data.time, native.reading.copy(), 0.0)

    @property
    def steps_natively(self) -> bool:
        """Whether step() runs in C (clients/plant/plant_step.c)."""
        return self._native is not None

    def _check_layout(self) -> None:
        """The fast paths rely on this order: actuators, then sensors (q, dq, force, torque) arm by arm."""
        m, n, dof = self.model, self.n_arms, self.dof
        names = []
        for p in self.cell.prefixes:
            names += [f"{p}q{i}" for i in range(1, dof + 1)] + [f"{p}dq{i}" for i in range(1, dof + 1)]
            names += [f"{p}ft_force", f"{p}ft_torque"]
        ctrl = [m.actuator(f"{p}motor{i}").id for p in self.cell.prefixes for i in range(1, dof + 1)]
        if (
            [m.sensor(i).name for i in range(len(names))] != names
            or int(m.sensor_adr[len(names) - 1]) + 3 != n * (2 * dof + 6)
            or ctrl != list(range(n * dof))
        ):
            raise ModelError("the cell's joints, actuators or sensors are not laid out arm by arm as the plant expects")

    def _read(self) -> SensorFrame:
        wall = self._wall_force if self._wall is not None else None
        return self.sensors.read(self.tick, self.data.time, self._raw, wall)

    def _sensor_wrench(self) -> np.ndarray:
        return -self._raw[:, 2 * self.dof :]

    def apply_wall(self) -> None:
        """Spring-damper plane: F = k_e * depth + b * depth rate, along the normal, at the deepest corners."""
        d = self.data
        wall = self._wall
        rot = d.xmat[self._box_body].reshape(3, 3)
        center = d.xpos[self._box_body]
        corners = center + self._corners @ rot.T
        depth = -(corners - self._wall_point) @ self._wall_normal
        touching = depth > 0.0
        force = np.zeros(6)
        normal_force = 0.0
        if np.any(touching):
            weights = depth[touching]
            point = (weights @ corners[touching]) / weights.sum()
            v_lin = d.qvel[self._box_dof : self._box_dof + 3]
            w_world = rot @ d.qvel[self._box_dof + 3 : self._box_dof + 6]
            v_point = v_lin + cross(w_world, point - center)
            depth_rate = -(v_point @ self._wall_normal)
            normal_force = max(0.0, wall.stiffness * depth.max() + wall.damping * depth_rate)
            f = normal_force * self._wall_normal
            if wall.friction > 0.0:
                v_t = v_point - (v_point @ self._wall_normal) * self._wall_normal
                speed = np.linalg.norm(v_t)
                f = f - wall.friction * normal_force * np.tanh(speed / 1e-3) * v_t / max(speed, 1e-12)
            force[:3] = f
            force[3:] = cross(point - center, f)
        d.xfrc_applied[self._box_body] = force
        self._wall_force = normal_force

    def truth_row(self, torques: np.ndarray, state_row: np.ndarray | None = None) -> np.ndarray:
        """The true state now and the torques about to be applied, as one vector, for a run's log (one numpy
        call a tick, far cheaper than a TrueState and its columns); `truth_columns` expands the rows.
        state_row: `truth_state_row()` taken earlier in the same tick, by a caller that had time then."""
        return np.concatenate((self.truth_state_row() if state_row is None else state_row, np.ravel(torques)))

    def truth_state_row(self) -> np.ndarray:
        """`truth_row` without its torques: for a caller that takes the state while it waits for them. The C
        step gathers it as it steps (a plant there has no wall, whose force is the row's last number): the
        state as of the last step or reset, which is the state now unless `data` was changed by hand since."""
        if self._native is not None:
            return self._native.truth.copy()
        return self._gathered_truth()

    def _gathered_truth(self) -> np.ndarray:
        return np.concatenate((*self._truth_views, (self._wall_force,)))

    def _views_for_truth(self) -> tuple[np.ndarray, ...]:
        """Views into MuJoCo's buffers of what `truth_state_row` reads, made once (each attribute of MjData
        makes a new array, a cost every row); the arms' joint positions as one slice where their
        addresses run on (a fancy index copies)."""
        d, box, dof = self.data, self._box_body, self._box_dof
        adr = self._q_flat
        if not np.all(np.diff(adr) == 1):
            raise ModelError("the arms' joint positions must follow one another in qpos (the cell's MJCF order)")
        q = d.qpos[adr[0] : adr[-1] + 1]
        wrenches = tuple(row[2 * self.dof :] for row in self._raw)  # each arm's sensor row: a 1-d view
        return (d.xpos[box], d.xmat[box], d.qvel[dof : dof + 6], q, *wrenches)

    def truth_columns(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """`truth_columns` of this plant's rows."""
        return truth_columns(rows, self.n_arms, self.dof)

    def expand_truth(self, columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A run log's arrays with its "truth" rows (`truth_row`, one a tick) replaced by their columns."""
        columns = dict(columns)
        columns.update(self.truth_columns(columns.pop("truth", np.zeros((0, 0)))))
        return columns

    def true_state(self) -> TrueState:
        """The exact state now (not what the sensors read)."""
        d = self.data
        rot = d.xmat[self._box_body].reshape(3, 3).copy()
        qv = d.qvel[self._box_dof : self._box_dof + 6]
        twist = np.concatenate([qv[:3], rot @ qv[3:]])
        return TrueState(
            time=float(d.time),
            q=d.qpos[self.qpos_adr],
            box_position=d.xpos[self._box_body].copy(),
            box_rotation=rot,
            box_twist=twist,
            wrench_sensor=self._sensor_wrench(),
            wall_force=self._wall_force,
        )


def truth_columns(rows: np.ndarray, n: int, dof: int) -> dict[str, np.ndarray]:
    """Rows of `truth_row` (ticks x width) as the log's columns: true_position [m], true_rotation (3x3),
    true_twist [m/s; rad/s] (world), true_q [rad], wrench_sensor_true [N; N m], env_true [N], torques [N m];
    for n arms of dof joints."""
    rows = np.asarray(rows, dtype=float).reshape(-1, 18 + n * dof + n * 6 + 1 + n * dof)
    rotation = rows[:, 3:12].reshape(-1, 3, 3)
    at = 18 + n * dof
    return {
        "true_position": rows[:, :3], "true_rotation": rotation,
        # the free joint's angular velocity is in the box's axes
        "true_twist": np.concatenate([rows[:, 12:15], np.einsum("kij,kj->ki", rotation, rows[:, 15:18])], axis=1),
        "true_q": rows[:, 18:at].reshape(-1, n, dof),
        "wrench_sensor_true": -rows[:, at : at + 6 * n].reshape(-1, n, 6),
        "env_true": rows[:, at + 6 * n],
        "torques": rows[:, at + 6 * n + 1 :].reshape(-1, n, dof),
    }
