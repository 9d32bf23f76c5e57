"""The coordination service: one control cycle of the paper's two-robot coordination layer.

Each cycle (docs/architecture.md, One cycle, step 3): movement and force synthesizers -> planner
reference -> F_e estimate -> HIC (eqs. 3-4, 8) -> internal-force PI -> load
distributor (QP) -> movement decomposer -> one setpoint per arm. The
supervisor picks the phase and watches the errors. The service knows no
joints: it sees arm states and sends setpoints, all in task space.
"""

from __future__ import annotations

import operator
import time
from collections.abc import Sequence
from itertools import repeat
from typing import NamedTuple

import numpy as np

from models.box import BoxSpec
from models.cell import Cell
from models.errors import ConfigError
from models.so3 import inverse_transform
from service.cooperation.states import Phase, TaskState
from service.cooperation.supervisor import Supervisor, TaskClock
from service.cooperation.task import TaskConfig, task_from_dict
from service.coordination.cycle_graph import LOGGED_SLICES, CycleGraph, logged_layout, scalar_inputs
from service.coordination.distributor import LoadDistributor
from service.coordination.feasibility import check_feasible
from service.coordination.force_estimation import make_estimator
from service.coordination.friction import FrictionSpec
from service.coordination.hic import HybridImpedanceController
from service.coordination.internal_force import InternalForceController
from service.coordination.planner import PathPlanner, rectangle_moves, waypoint_moves
from service.coordination.synthesizers import synthesize_motion
from service.stability import stable_cycle_ticks
from service.wire.messages import ARM_SETPOINT_WIRE_SIZE, SETPOINT_WIRE_WRENCH, ArmSetpoint, ArmState, StatesOfBodies
from solvers.backends import make_backend
from solvers.priority import Priority

_NO_HOLD = np.eye(4)
"""The hold pose the cycle graph is given while the task is not stopped (unused then)."""

INTERNAL_TOLERANCE = 1e-3
"""[N] internal residual of the distribution past which the limits are said to bind (anti-windup)."""

BLEND_TIME = 0.05
"""[s] over which a change of priority blends the commanded wrenches, so that they never jump."""

SLIP_ON, SLIP_OFF = 0.8, 0.6
"""Switched priority: shares of the friction pyramid's slope where a pad is near slip, and safe again."""

FRICTION_MARGIN = 0.6
"""Share of the pads' friction coefficient the load distributor may plan with (the internal-force loop is
not exact)."""

CHANGEABLE = {
    "priority": None, "weight_hic": None, "weight_internal": None, "internal_force": None,
    "gains": ("internal_kp", "internal_ki", "relative_damping"), "limits": None,
}
"""Task settings an operator may change while the task runs (applied at a cycle boundary); for a nested
section, the fields of it that may change (None: all of them). The rest is fixed for the task's life."""


class CycleRecord(NamedTuple):
    """What one cycle decided and measured, for logs (world frame, SI units). A tuple: a process that keeps one
    a cycle for its log keeps it as a plain tuple of its fields (`(*record,)`), which holds no object the
    garbage collector tracks, so it is never traversed again (records kept as objects would make every full
    collection walk the whole log: a stall of the service's loop that grows with the run).

    logged: the cycle graph's LOGGED output, whose parts (object_twist, object_wrench: W F_C from the sensors,
    env_estimate, ref_position, ref_rotation, env_command, grasp_measured (n, 6)) are views made when read: a
    service process reads them only when it writes its log.
    phase, priority: the cycle's Phase and Priority as plain strs, equal to the members (a member is an object
    the garbage collector tracks: it would keep the tuple tracked).
    """

    phase: str
    priority: str
    object_pose: np.ndarray  # 4x4, synthesized from the arms' states
    wrench_command: np.ndarray  # F_o^d
    grasp_command: np.ndarray  # (n, 6) F_Ci^d
    logged: np.ndarray
    squeeze_desired: float
    squeeze_measured: float
    qp_status: str
    qp_iterations: int
    qp_time_us: float  # [us] the whole distribution's wall time: posing, every stage, a blend's second call
    fallback: bool

    object_position = property(lambda self: self.object_pose[:3, 3])
    object_rotation = property(lambda self: self.object_pose[:3, :3])
    object_twist = property(lambda self: self.logged[LOGGED_SLICES["object_twist"]])
    object_wrench = property(lambda self: self.logged[LOGGED_SLICES["object_wrench"]])
    env_estimate = property(lambda self: self.logged[LOGGED_SLICES["env_estimate"]])
    ref_position = property(lambda self: self.logged[LOGGED_SLICES["ref_position"]])
    ref_rotation = property(lambda self: self.logged[LOGGED_SLICES["ref_rotation"]].reshape(3, 3))
    env_command = property(lambda self: self.logged[LOGGED_SLICES["env_command"]])
    grasp_measured = property(lambda self: self.logged[LOGGED_SLICES["grasp_measured"]].reshape(-1, 6))

    def columns(self) -> dict:
        """The record as the run log's named columns (one row per cycle)."""
        return {
            "phase": self.phase, "priority": self.priority, "ref_position": self.ref_position,
            "ref_rotation": self.ref_rotation, "measured_position": self.object_position,
            "measured_rotation": self.object_rotation, "measured_twist": self.object_twist,
            "measured_object_wrench": self.object_wrench, "grasp_command": self.grasp_command,
            "grasp_measured": self.grasp_measured, "squeeze_desired": self.squeeze_desired,
            "squeeze_measured": self.squeeze_measured, "env_command": self.env_command,
            "env_estimate": self.env_estimate, "wrench_command": self.wrench_command,
            "qp_status": self.qp_status, "qp_iterations": self.qp_iterations, "qp_time_us": self.qp_time_us,
            "fallback": self.fallback,
        }

    TEXT = ("phase", "priority", "qp_status")
    """The fields that are strs."""

    @staticmethod
    def row_columns(n: int) -> list[tuple[str, tuple[int, ...]]]:
        """The record's fields as a record file's columns, (name, shape) in field order, for n arms."""
        logged = (logged_layout(n).size,)
        shapes = {"object_pose": (4, 4), "wrench_command": (6,), "grasp_command": (n, 6), "logged": logged}
        return [(name, shapes.get(name, ())) for name in CycleRecord._fields]

    @staticmethod
    def log_from_rows(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """`columns()` of many cycles at once, from a record file's columns (first axis: cycle)."""
        pose, logged = rows["object_pose"], rows["logged"]
        part = {name: logged[:, where] for name, where in LOGGED_SLICES.items()}
        return {
            "phase": rows["phase"], "priority": rows["priority"], "ref_position": part["ref_position"],
            "ref_rotation": part["ref_rotation"].reshape(-1, 3, 3), "measured_position": pose[:, :3, 3],
            "measured_rotation": pose[:, :3, :3], "measured_twist": part["object_twist"],
            "measured_object_wrench": part["object_wrench"], "grasp_command": rows["grasp_command"],
            "grasp_measured": part["grasp_measured"].reshape(len(logged), -1, 6),
            "squeeze_desired": rows["squeeze_desired"], "squeeze_measured": rows["squeeze_measured"],
            "env_command": part["env_command"], "env_estimate": part["env_estimate"],
            "wrench_command": rows["wrench_command"], "qp_status": rows["qp_status"],
            "qp_iterations": rows["qp_iterations"].astype(int), "qp_time_us": rows["qp_time_us"],
            "fallback": rows["fallback"].astype(bool),
        }


def _in_force(priority: Priority) -> Priority:
    """The priority a task set to `priority` starts at: switched starts with the HIC first."""
    return Priority.HIC_FIRST if priority == Priority.SWITCHED else priority


def _moves_of(task: TaskConfig) -> list:
    """The task's path as the planner's minimum-jerk moves."""
    path = task.path
    if path.kind == "rectangle":
        return rectangle_moves(path.width, path.height, path.peak_speed, path.corner_blend, path.laps)
    return waypoint_moves(path.points)


def _friction_of(task: TaskConfig, cell: Cell) -> FrictionSpec | None:
    """The pads the distributor plans with (FRICTION_MARGIN of their mu), or None for a welded grasp."""
    if task.grasp != "frictional":
        return None
    return FrictionSpec(mu=FRICTION_MARGIN * cell.config.pad_friction, torsion=0.01,
                        pad_half_size=cell.specs[0].claw.pad_half_size, min_normal=2.0)


class CoordinationService:
    """The coordination layer for one task, fed arm states and returning arm setpoints."""

    def __init__(self, task: TaskConfig, box: BoxSpec, box_T_grasps: list[np.ndarray], capacities_kg: list[float],
                 period: float, friction: FrictionSpec | None = None):
        self.task = task
        self.box = box
        self.box_T_grasps = box_T_grasps
        self._grasp_T_boxes = [inverse_transform(b) for b in box_T_grasps]
        self.period = period
        self.n = len(box_T_grasps)
        imp = task.impedance
        self.hic = HybridImpedanceController(period, task.S, imp.mass, imp.damping, imp.stiffness,
                                             box.mass, np.diag(box.inertia))
        self.estimator = make_estimator(task.estimator, period, box.mass, np.diag(box.inertia))
        self.internal = InternalForceController(period, task.gains.internal_kp, task.gains.internal_ki,
                                                4 * (self.n - 1))
        self.distributor = LoadDistributor(capacities_kg, make_backend(task.backend), friction)
        self.friction = friction
        self.planner: PathPlanner | None = None
        self.supervisor: Supervisor | None = None
        self.priority = _in_force(task.priority)  # this cycle's (switched: hic_first or internal_first)
        self._blend_from: Priority | None = None
        self._blend_start = 0.0
        self._hold_pose: np.ndarray | None = None
        self.task_clock = TaskClock()
        self._elapsed = 0.0  # [s] task time as of the last cycle
        # a cycle after skipped ticks integrates over them, up to what the target impedance stays stable for
        self.max_cycle_ticks = stable_cycle_ticks(imp.mass, imp.damping, imp.stiffness, period)
        self.lost_ticks = 0  # ticks beyond max_cycle_ticks that the task clock did not count
        self.last_errors = (0.0, 0.0, 0.0)  # position [m], orientation [rad], internal force [N], measured
        self.moves = _moves_of(task)
        self.graph = CycleGraph(self)

    @classmethod
    def for_cell(cls, task: TaskConfig, cell: Cell, period: float) -> CoordinationService:
        """The service for `task` on `cell`: its grasp frames, the arms' capacities and, for pads, friction.
        ConfigError if the cell cannot hold the task's squeeze or load (service.coordination.feasibility)."""
        cls.check_task(task, cell)
        return cls(task, cell.box, [cell.box_T_grasp(k) for k in range(len(cell.specs))],
                   [s.rated_payload for s in cell.specs], period, _friction_of(task, cell))

    @staticmethod
    def check_task(task: TaskConfig, cell: Cell) -> None:
        """ConfigError naming what binds, by how much, if `cell` cannot hold `task`'s squeeze or load at all
        (service.coordination.feasibility)."""
        moves = _moves_of(task)
        points = np.array([cell.box_T_grasp(k)[:3, 3] for k in range(len(cell.specs))])
        check_feasible(task.internal_force, cell.box.mass, points, [s.rated_payload for s in cell.specs],
                       [s.name for s in cell.specs], moves, _friction_of(task, cell))

    def start(self, states: list[ArmState], running: bool = True) -> None:
        """Take the arms' current states as the task's start; run at once, or wait for `command("start")`.

        Waiting, the task clock stands still in the hold phase: the box is held where it is.
        """
        pose, twist = synthesize_motion([s.pose for s in states], self.box_T_grasps, [s.twist for s in states])
        self.planner = PathPlanner(pose[:3, 3], self.moves, pose[:3, :3], self.box.mass, np.array(self.task.env_force))
        self.supervisor = Supervisor(self.task, self.planner.duration)
        self.hic.reset(pose)
        self.estimator.reset()
        self.internal.reset()
        self.task_clock = TaskClock(running)
        self._started = running

    @property
    def state(self) -> TaskState:
        """waiting (for start), running, paused, stopped (safe stop, holding), done; idle before start()."""
        if self.supervisor is None:
            return TaskState.IDLE
        if self.supervisor.phase(self._elapsed) == Phase.DONE:
            return TaskState.DONE
        if self.supervisor.stop_reason is not None:
            return TaskState.STOPPED
        if not self.task_clock.running:
            return TaskState.PAUSED if self._started else TaskState.WAITING
        return TaskState.RUNNING

    def command(self, name: str) -> TaskState:
        """An operator's command between cycles: start, pause, resume or stop; the new state.

        ConfigError when the command does not apply to the current state (nothing changes then).
        """
        allowed = {"start": (TaskState.WAITING,), "pause": (TaskState.RUNNING,), "resume": (TaskState.PAUSED,),
                   "stop": (TaskState.WAITING, TaskState.RUNNING, TaskState.PAUSED)}
        if name not in allowed:
            raise ConfigError(f"command must be one of {', '.join(allowed)}, got {name!r}")
        state = self.state
        if state not in allowed[name]:
            raise ConfigError(f"cannot {name}: the task is {state} ({name} applies when {' or '.join(allowed[name])})")
        if name == "stop":
            self.supervisor.stop(self._elapsed, "operator stop")
            self.task_clock.set_running(True)  # the stopped task's final hold runs on the task clock
        else:
            self.task_clock.set_running(name != "pause")
            self._started = True
        return self.state

    def settings(self) -> dict:
        """The task settings an operator may change (see CHANGEABLE), as plain data."""
        data = self.task.model_dump(mode="json")
        out = {}
        for key, fields in CHANGEABLE.items():
            out[key] = data[key] if fields is None else {f: data[key][f] for f in fields}
        return out

    def change_settings(self, changes: dict) -> dict:
        """Validate and apply `changes` (a subset of settings()) at once; the new settings.

        ConfigError names the first bad field; then nothing is applied.
        """
        if not isinstance(changes, dict):
            raise ConfigError("settings: expected an object of field names and values")
        data = self.task.model_dump(mode="json")
        for key, value in changes.items():
            if key not in CHANGEABLE:
                raise ConfigError(f"settings: {key} cannot change while the task runs; "
                                  f"changeable: {', '.join(CHANGEABLE)}")
            fields = CHANGEABLE[key]
            if fields is None and not isinstance(value, dict):
                data[key] = value
                continue
            if not isinstance(value, dict):
                raise ConfigError(f"settings: {key} is a section: give an object of its fields")
            for field_name, field_value in value.items():
                if (fields is not None and field_name not in fields) or field_name not in data[key]:
                    allowed = fields if fields is not None else tuple(data[key])
                    raise ConfigError(f"settings: {key}.{field_name} cannot change while the task runs; "
                                      f"changeable in {key}: {', '.join(allowed)}")
                data[key][field_name] = field_value
        task = task_from_dict(data, "settings")
        old_priority = self.task.priority
        self.task = task
        self.internal.kp, self.internal.ki = task.gains.internal_kp, task.gains.internal_ki
        if self.supervisor is not None:
            self.supervisor.task = task
        if task.priority != old_priority:
            new = _in_force(task.priority)
            if new != self.priority:
                self._blend_from, self._blend_start, self.priority = self.priority, self.task_clock.real_time, new
        return self.settings()

    @property
    def done(self) -> bool:
        return self.supervisor is not None and self.supervisor.phase(self._elapsed) == Phase.DONE

    @property
    def elapsed(self) -> float:
        """[s] task time as of the last cycle."""
        return self._elapsed

    @property
    def phase(self) -> Phase | None:
        """The supervisor's phase as of the last cycle; None before start()."""
        return None if self.supervisor is None else self.supervisor.phase(self._elapsed)

    def safe_stop(self, reason: str) -> None:
        """Stop the task safely now (the box held where it is, the squeeze kept), for `reason`; nothing before
        start() or once the task is done."""
        if self.supervisor is not None and not self.done:
            self.supervisor.stop(self._elapsed, reason)

    def _choose_priority(self, states: Sequence[ArmState], squeeze_desired: float, elapsed: float) -> Priority:
        """The priority this cycle; for switched the supervisor's choice from the grasp state.

        A frictional grasp near slip (a pad's tangential/normal force past SLIP_ON of the friction
        pyramid's slope) puts the internal force first, so that the motion yields and the grip keeps
        its squeeze, provided the desired squeeze is at least what the current load needs; the HIC comes
        first again below SLIP_OFF. With the HIC first the friction limits still take whatever squeeze
        carrying the box needs.
        """
        if self.task.priority != Priority.SWITCHED:
            return self.task.priority
        wanted = self.priority
        if self.friction is not None:
            slope = self.friction.mu / np.sqrt(2.0)
            worst, needed = 0.0, 0.0
            for s in states:
                r = s.pose[:3, :3]
                f = s.wrench[:3]
                normal = f @ r[:, 2]
                tangential = max(abs(f @ r[:, 0]), abs(f @ r[:, 1]))
                if normal > self.friction.min_normal:
                    worst = max(worst, tangential / (slope * normal))
                needed = max(needed, tangential / slope)
            if worst > SLIP_ON and squeeze_desired >= needed:
                wanted = Priority.INTERNAL_FIRST
            elif worst < SLIP_OFF or squeeze_desired < needed:
                wanted = Priority.HIC_FIRST
        if wanted != self.priority:
            self._blend_from, self._blend_start, self.priority = self.priority, self.task_clock.real_time, wanted
        return self.priority

    def cycle(self, states: list[ArmState], ticks: int = 1) -> tuple[list[ArmSetpoint], CycleRecord]:
        """One control cycle (`cycle_bodies`): the arms' setpoints, each carrying its message body."""
        bodies, motion, wrenches, record = self._cycle([s.wire_body() for s in states], states, ticks)
        n = self.n
        return list(map(ArmSetpoint, motion[:, :16].reshape(n, 4, 4), motion[:, 16:22], motion[:, 22:28],
                        wrenches, repeat(None), bodies)), record  # each field a view (rows of the arrays)

    def cycle_bodies(self, bodies: list[np.ndarray], ticks: int = 1) -> tuple[np.ndarray, CycleRecord]:
        """The same cycle on the arms' ARM_STATE message bodies, its setpoints as their ARM_SETPOINT bodies
        (n x 25, row by arm): what a service process receives and sends. The ArmStates are made only when the
        cycle needs more than its fused graph (a QP, a blend, a stop, a frictional switched task): making
        them and the ArmSetpoints every cycle would cost the process CPU it needs for the loop."""
        setpoints, _, _, record = self._cycle(bodies, StatesOfBodies(bodies), ticks)
        return setpoints, record

    def _cycle(self, bodies: list[np.ndarray], states: Sequence[ArmState], ticks: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, CycleRecord]:
        """One control cycle, `ticks` periods T after the last (more than one when a real-time service skipped
        ticks): the task clock counts them, the service needs no time of its own.

        The HIC integrates over the ticks, up to max_cycle_ticks (section 4's bound for the target impedance;
        the rest is counted in lost_ticks), the F_e estimate over all of them (the states moved over all);
        the internal-force PI one period per cycle
        (service.coordination.cycle_graph.SCALAR_INPUTS says why). The arithmetic is one
        evaluation of the fused cycle graph (service.coordination.cycle_graph); what stays here is the task's
        logic: phase, reference, priority, the QP when the fast path does not hold, and the blend between
        priorities.
        bodies: the arms' ARM_STATE bodies; states: the same as ArmStates, read only off the fast path.
        Returns the setpoints' message bodies (n x 25), their motion (n x 28: pose row by row, twist,
        acceleration), their grasp wrenches (n x 6) and the record.
        """
        sampled = ticks  # the states' own spacing, for the estimate
        if ticks != 1:
            try:
                sampled = operator.index(ticks)
            except TypeError:
                sampled = 0
            if sampled < 1:
                raise ValueError(f"ticks must be a whole number of periods >= 1, got {ticks!r}")
            ticks = min(sampled, self.max_cycle_ticks)
            self.lost_ticks += sampled - ticks
            self.task_clock.advance((ticks - 1) * self.period)  # the ticks skipped since the last cycle
        elapsed = self.task_clock.time
        self._elapsed = elapsed
        sup = self.supervisor
        phase = sup.phase(elapsed)
        ramp = sup.ramp(elapsed)
        stopped = phase == Phase.STOPPED
        if stopped and self._hold_pose is None:
            self._hold_pose = synthesize_motion([s.pose for s in states], self.box_T_grasps, [s.twist for s in states],
                                                self._grasp_T_boxes)[0]
        rate, rate_dot = self.task_clock.rate() if phase == Phase.MOVE else (1.0, 0.0)
        squeeze_desired = ramp * self.task.internal_force
        last = self.distributor.last_result
        limited = last is not None and max(last.internal_residual, last.hic_residual) > INTERNAL_TOLERANCE
        gains = self.task.gains
        scalars = scalar_inputs(path_time=sup.path_time(elapsed), rate=rate, rate_dot=rate_dot, ramp=ramp,
                                stopped=float(stopped), squeeze_desired=squeeze_desired, hold_integral=float(limited),
                                internal_kp=self.internal.kp, internal_ki=self.internal.ki,
                                relative_damping=gains.relative_damping, dt=ticks * self.period,
                                sample_dt=sampled * self.period)
        out = self.graph.evaluate(bodies, scalars, self._hold_pose if self._hold_pose is not None else _NO_HOLD,
                                  self.planner.origin, self.planner.rotation, self.hic.pose_s, self.hic.twist_s,
                                  self.estimator.state, self.internal.integral)
        pose = out.pose.reshape(4, 4)
        hic_wrench, internal_target = out.wrench_command, out.internal_target
        self.hic.commit(out.pose_s.reshape(4, 4), out.twist_s, out.error)
        self.estimator.state = out.estimator_state
        self.internal.integral = out.integral
        fits, r_hic, r_int, pos_err, rot_err, internal_err, squeeze_measured = out.scalars.tolist()  # SCALAR_OUTPUTS
        fast = (out.x, fits >= 1.0, r_hic, r_int)
        motion = out.setpoints.reshape(self.n, 28)

        priority = self._choose_priority(states, squeeze_desired, elapsed)
        weights = (self.task.weight_hic, self.task.weight_internal)
        started_ns = time.perf_counter_ns()
        wrenches, result, fallback = self.distributor.distribute(states, pose[:3, 3], hic_wrench, internal_target,
                                                                 priority, weights, fast=fast)
        if self._blend_from is not None:
            alpha = (self.task_clock.real_time - self._blend_start) / BLEND_TIME
            if alpha >= 1.0:
                self._blend_from = None
            else:
                old, _, _ = self.distributor.distribute(states, pose[:3, 3], hic_wrench, internal_target,
                                                        self._blend_from, weights, secondary=True, fast=fast)
                wrenches = (1.0 - alpha) * old + alpha * wrenches
        distribution_us = (time.perf_counter_ns() - started_ns) * 1e-3

        # each setpoint's message body (the graph's motion as it travels, then the wrench): a robot's graph
        # reads that body, in process as over the network
        n = self.n
        setpoint_bodies = out.setpoint_bodies.reshape(n, ARM_SETPOINT_WIRE_SIZE)  # fresh each cycle: ours to write
        setpoint_bodies[:, SETPOINT_WIRE_WRENCH] = wrenches  # the fast path's where it held (no concatenate)
        self.last_errors = (pos_err, rot_err, internal_err)
        sup.watch(elapsed, pos_err, rot_err, internal_err)
        record = CycleRecord(  # positional, in the fields' order: the cheapest call
            str(phase), str(priority), pose, hic_wrench, wrenches, out.logged, squeeze_desired, squeeze_measured,
            result.status if result is not None else "error", result.iterations if result is not None else 0,
            distribution_us, fallback)
        self.task_clock.advance(self.period)
        return setpoint_bodies, motion, wrenches, record
