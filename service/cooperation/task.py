"""The cooperation layer's task: what to carry, how, along which path, with which impedance and priorities.

A task file is TOML or YAML; every field has a default and a unit, and a bad
value is refused with the field's path and its allowed range (pydantic).
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from models.cell import WallConfig
from models.errors import ConfigError
from service.cooperation.clock import Clock
from solvers.priority import Priority

Six = tuple[float, float, float, float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


MAX_TASK_SECONDS = 600.0
"""[s] the longest task a file may ask for (a path's last waypoint, a hold)."""
MAX_WAYPOINTS = 10_000
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""A task's name: it names the run folder, so letters, digits, '_', '.', '-' only, 64 at most."""
ENV_FORCE_LIMIT, ENV_MOMENT_LIMIT = 200.0, 50.0
"""[N], [N m] the largest commanded environment force and moment per axis."""


class RectanglePath(_Strict):
    """The box's centre around a rectangle in the world Y-Z plane, centred on its start.

    width [m] along Y, height [m] along Z, peak_speed [m/s] of each edge,
    corner_blend: fraction of an edge's time overlapped with the next (0 stops
    at every corner), laps around.
    """

    kind: Literal["rectangle"] = "rectangle"
    width: float = Field(default=0.20, gt=0.0, le=0.30)
    height: float = Field(default=0.15, gt=0.0, le=0.20)
    peak_speed: float = Field(default=0.10, gt=0.0, le=0.5)
    corner_blend: float = Field(default=0.3, ge=0.0, lt=1.0)
    laps: int = Field(default=1, ge=1, le=20)


class WaypointPath(_Strict):
    """Timed waypoints (t [s], y [m], z [m]), offsets from the box's start, t strictly increasing."""

    kind: Literal["waypoints"] = "waypoints"
    points: list[tuple[float, float, float]] = Field(min_length=1, max_length=MAX_WAYPOINTS)

    @field_validator("points")
    @classmethod
    def _increasing(cls, points):
        times = [p[0] for p in points]
        if times[0] <= 0 or any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("waypoint times must be positive and strictly increasing")
        if times[-1] > MAX_TASK_SECONDS:
            raise ValueError(f"the last waypoint's time must be at most {MAX_TASK_SECONDS:g} s, got {times[-1]:g}")
        if any(abs(y) > 0.15 or abs(z) > 0.1 for _, y, z in points):
            raise ValueError("waypoints must stay within 0.15 m (y) and 0.10 m (z) of the start")
        return points


class Impedance(_Strict):
    """Target impedance of the HIC, per object direction [x, y, z, rx, ry, rz].

    mass [kg, kg m^2], damping [N s/m, N m s/rad], stiffness [N/m, N m/rad].
    The defaults: omega_n = 30 rad/s and xi = 1 at 10 kg and 0.2 kg m^2.
    """

    mass: Six = (10.0, 10.0, 10.0, 0.2, 0.2, 0.2)
    damping: Six = (600.0, 600.0, 600.0, 12.0, 12.0, 12.0)
    stiffness: Six = (9000.0, 9000.0, 9000.0, 180.0, 180.0, 180.0)

    @field_validator("mass")
    @classmethod
    def _positive_mass(cls, v):
        if any(m <= 0 or m > 1e4 for m in v):
            raise ValueError("every target mass must be in (0, 1e4]")
        return v

    @field_validator("damping", "stiffness")
    @classmethod
    def _non_negative(cls, v):
        if any(x < 0 or x > 1e7 for x in v):
            raise ValueError("must be in [0, 1e7] in every direction")
        return v


class Phases(_Strict):
    """Durations [s] of the supervisor's phases around the motion."""

    hold: float = Field(default=0.1, ge=0.0, le=10.0)
    squeeze: float = Field(default=0.3, ge=0.01, le=10.0)
    settle: float = Field(default=0.4, ge=0.0, le=10.0)
    final_hold: float = Field(default=0.1, ge=0.0, le=10.0)


class Limits(_Strict):
    """Past any of these the supervisor stops safely: holds the box where it is, internal force kept."""

    position_error: float = Field(default=0.01, gt=0.0, le=0.2, description="[m]")
    orientation_error: float = Field(default=0.1, gt=0.0, le=1.0, description="[rad]")
    internal_force_error: float = Field(default=10.0, gt=0.0, le=200.0, description="[N]")


class Gains(_Strict):
    """Robot controllers' gains (eq. 14) and the internal-force loop.

    kp [1/s^2], kv [1/s], ki [1/s^3] of each arm's motion loop; internal_kp
    [1], internal_ki [1/s] of the internal-force PI; relative_damping [1], the share of kv
    that also damps the arms' motion relative to the object (see the movement decomposer);
    velocity_cutoff [Hz] of the first-order low pass on each arm's joint-velocity readings (0: raw).
    """

    kp: float = Field(default=1600.0, gt=0.0, le=1e5)
    kv: float = Field(default=80.0, gt=0.0, le=1e3)
    ki: float = Field(default=0.0, ge=0.0, le=1e6)
    internal_kp: float = Field(default=0.3, ge=0.0, le=1.0)
    internal_ki: float = Field(default=1300.0, ge=0.0, le=1500.0)
    relative_damping: float = Field(default=0.0, ge=0.0, le=1.0)
    velocity_cutoff: float = Field(default=35.0, ge=0.0, le=500.0)


REALTIME_INTERNAL_KI = 400.0
"""[1/s] the internal-force integral gain for a cell whose setpoints are applied one tick late or more (real
time over Zenoh: each robot answers a frame at once with the newest setpoint). Measured in process with the
setpoints delayed (tests/clients/runs/test_closed_loop.py, docs/performance.md): the default 1300 /s passes the
internal-force limit with one tick of delay; 400 /s stays stable with a steady delay of up to 3 ticks."""


def task_for_clock(task: TaskConfig, clock: Clock) -> tuple[TaskConfig, str | None]:
    """The task a cell on `clock` runs: as given in lockstep; pipelined and in real time, where setpoints apply
    a tick late or more, with its internal-force integral gain at most REALTIME_INTERNAL_KI. And a line saying
    what was lowered (None when nothing was)."""
    ki = task.gains.internal_ki
    if clock == Clock.LOCKSTEP or ki <= REALTIME_INTERNAL_KI:
        return task, None
    gains = task.gains.model_copy(update={"internal_ki": REALTIME_INTERNAL_KI})
    return (task.model_copy(update={"gains": gains}),
            f"{clock}: internal_ki {ki:g} -> {REALTIME_INTERNAL_KI:g} /s (setpoints apply a tick late or more)")


class TaskConfig(_Strict):
    """A task of the cooperation layer."""

    name: str = Field(default="rectangle", description="names the run folder: letters, digits, '_', '.', '-', "
                                                       "at most 64, the first a letter or a digit")
    grasp: Literal["rigid", "frictional"] = "rigid"
    environment: Literal["free", "contact"] = Field(
        default="free", validation_alias=AliasChoices("environment", "mode"),
        description="free space, or contact with the wall (`mode` in older task files)")
    path: Annotated[RectanglePath | WaypointPath, Field(discriminator="kind")] = RectanglePath()
    selection: tuple[int, int, int, int, int, int] = Field(
        default=(1, 1, 1, 1, 1, 1), description="S: 1 position-controlled, 0 force-controlled, per direction"
    )
    impedance: Impedance = Impedance()
    internal_force: float = Field(default=10.0, ge=0.0, le=100.0, description="[N] desired squeeze F_r^d")
    env_force: Six = Field(default=(0.0,) * 6, description="[N, N m] F_d, the commanded environment force")
    priority: Priority = Priority.HIC_FIRST
    weight_hic: float = Field(default=1.0, gt=0.0, le=1e6)
    weight_internal: float = Field(default=1.0, gt=0.0, le=1e6)
    estimator: Literal["eq5", "eq6", "filtered", "observer"] = "observer"
    backend: Literal["daqp", "proxsuite", "osqp"] = "daqp"
    phases: Phases = Phases()
    limits: Limits = Limits()
    gains: Gains = Gains()
    wall: WallConfig | None = None

    @field_validator("name")
    @classmethod
    def _folder_name(cls, v):
        if not re.fullmatch(NAME_PATTERN, v):
            raise ValueError("a name is 1 to 64 letters, digits, '_', '.' or '-', the first a letter or a digit "
                             "(it names the run folder)")
        return v

    @field_validator("selection")
    @classmethod
    def _binary(cls, v):
        if any(s not in (0, 1) for s in v):
            raise ValueError("every entry must be 0 (force) or 1 (position)")
        return v

    @field_validator("env_force")
    @classmethod
    def _bounded_env_force(cls, v):
        if any(abs(f) > ENV_FORCE_LIMIT for f in v[:3]) or any(abs(m) > ENV_MOMENT_LIMIT for m in v[3:]):
            raise ValueError(f"must be within +-{ENV_FORCE_LIMIT:g} N (forces) and +-{ENV_MOMENT_LIMIT:g} N m "
                             "(moments) per axis")
        return v

    @model_validator(mode="after")
    def _contact_needs_wall(self) -> TaskConfig:
        if self.environment == "contact" and self.wall is None:
            raise ValueError("environment 'contact' needs a wall")
        if self.environment == "free" and any(s == 0 for s in self.selection):
            raise ValueError("environment 'free' has nothing to push on: every selection entry must be 1")
        return self

    @property
    def S(self) -> np.ndarray:
        return np.diag(np.array(self.selection, dtype=float))


def _format_error(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "(top level)"
    given = repr(first.get("input"))
    given = given if len(given) <= 80 else f"{given[:60]}... ({len(given)} characters)"
    return f"{source}: {where}: {first['msg']} (got {given})"


def load_task(path: str | Path) -> TaskConfig:
    """Read a TOML (.toml), YAML (.yaml, .yml) or JSON (.json) task file; ConfigError names the bad field."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the task file: {err.strerror}") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: a task file must be UTF-8 text, byte {err.start} is not") from err
    if path.suffix not in (".toml", ".yaml", ".yml", ".json"):
        raise ConfigError(f"{path}: a task file must end in .toml, .yaml, .yml or .json")
    try:
        if path.suffix == ".toml":
            raw = tomllib.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            raw = yaml.safe_load(text)
            raw = {} if raw is None else raw
        else:
            raw = json.loads(text)
    except (tomllib.TOMLDecodeError, yaml.YAMLError, json.JSONDecodeError, ValueError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"{path}: not valid {path.suffix[1:].upper()}: {first}") from err
    return task_from_dict(raw, str(path))


def task_from_dict(raw: dict, source: str = "task") -> TaskConfig:
    """A TaskConfig from plain data; ConfigError names the bad field and the allowed range."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of task fields, got {type(raw).__name__}")
    try:
        return TaskConfig(**raw)
    except ValidationError as err:
        raise ConfigError(_format_error(err, source)) from err


def builtin_task(name: str) -> TaskConfig:
    """The built-in tasks: `rectangle` (the paper's experiment), `wall` (pressing while sliding), `frictional`."""
    if name == "rectangle":
        return TaskConfig()
    if name == "wall":
        return TaskConfig(
            name="wall",
            environment="contact",
            selection=(1, 1, 0, 1, 1, 1),
            env_force=(0.0, 0.0, 10.0, 0.0, 0.0, 0.0),  # the wall pushes up 10 N: the box presses down 10 N
            path=WaypointPath(points=[(2.0, 0.08, 0.0), (6.0, -0.08, 0.0), (8.0, 0.0, 0.0)]),
            wall=WallConfig(normal=(0.0, 0.0, 1.0), point=(0.0, 0.0, 0.355), stiffness=5000.0, damping=50.0,
                            friction=0.0),
        )
    if name == "frictional":
        # the box held by friction alone: softer internal-force loop (the pads' contacts are far less stiff
        # than the rigid grasp) with the arms damping their relative motion, and a squeeze above what
        # carrying the box needs at the distributor's friction margin (25.7 N along this path) and below what
        # the SV3X can push (29.43 N): CoordinationService.check_task
        return TaskConfig(
            name="frictional", grasp="frictional", priority=Priority.SWITCHED, internal_force=28.0,
            path=RectanglePath(width=0.10, height=0.08),
            gains=Gains(internal_kp=0.0, internal_ki=50.0, relative_damping=1.0),
        )
    raise ConfigError(f"unknown task {name!r}: expected rectangle, wall, frictional or a task file path")
