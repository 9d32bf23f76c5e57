"""The cell: two arms on the floor facing each other along world X, the box between the claws.

`CellConfig` is the validated description (placements, grasp type, optional
wall); `Cell` turns it into the MuJoCo model text and the frames the plant and
the checks need. Arm k grasps the box's k-th face: arm 0 the -x face, arm 1 the
+x face, so arm 0 stands on the -x side.
"""

from __future__ import annotations

from functools import cached_property
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from scipy.spatial.transform import Rotation

from models.arms import GRAVITY, ArmSpec, arm_spec
from models.box import BoxSpec, grasp_positions, grasp_rotations
from models.dh import forward_kinematics
from models.ik import solve_ik, solve_ik_global
from models.mjcf import arm_actuators, arm_body, arm_defaults, arm_sensors, fmt, quat_wxyz

Vector3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ArmPlacement(_Strict):
    """Where an arm's mounting plate stands: position [m] in the world, yaw [rad] about world z.

    posture_hint [rad]: where inverse kinematics starts when it places the arm
    on the box (it picks the arm's posture family: elbow up, wrist rolled);
    None searches from many starts.
    """

    arm: Literal["up6", "sv3x"]
    base_position: Vector3
    base_yaw: float = Field(ge=-np.pi, le=np.pi)
    posture_hint: tuple[float, float, float, float, float, float] | None = None


class WallConfig(_Strict):
    """A plane the box can be pressed against: the environment of the HIC's force directions.

    normal: unit vector out of the wall, toward the box (world); point: a point
    of the wall's surface [m]; stiffness k_e [N/m] and damping [N s/m] of the
    contact; friction: Coulomb coefficient along the wall (0: frictionless).
    """

    normal: Vector3 = (0.0, 0.0, 1.0)
    point: Vector3 = (0.0, 0.0, 0.355)  # a table touching the nominal box's bottom face
    stiffness: float = Field(default=5000.0, gt=0.0, le=1e6)
    damping: float = Field(default=20.0, ge=0.0, le=1e4)
    friction: float = Field(default=0.0, ge=0.0, le=2.0)

    @field_validator("normal")
    @classmethod
    def _unit(cls, v: Vector3) -> Vector3:
        n = np.linalg.norm(v)
        if not np.isfinite(n) or n < 1e-9:
            raise ValueError("must be a non-zero vector")
        return tuple(float(x) for x in np.asarray(v) / n)


class MismatchConfig(_Strict):
    """How the simulated arms differ from the controllers' models (the models stay nominal).

    link_mass_scale: every link's mass and inertia times this; friction_share:
    Coulomb joint friction as this share of each joint's torque limit.
    """

    link_mass_scale: float = Field(default=1.0, ge=0.5, le=2.0)
    friction_share: float = Field(default=0.0, ge=0.0, le=0.1)

    @classmethod
    def nominal(cls) -> MismatchConfig:
        """The nominal run's mismatch: links 10 % heavier, friction 1 % of the torque limits."""
        return cls(link_mass_scale=1.10, friction_share=0.01)


class CellConfig(_Strict):
    """The cell's layout and grasp. Defaults are the reference cell (see models/README.md)."""

    arms: tuple[ArmPlacement, ArmPlacement] = (
        ArmPlacement(
            arm="sv3x", base_position=(-0.72, 0.0, 0.0), base_yaw=0.0,
            posture_hint=(0.0, 0.32, 0.41, 0.0, -0.72, 3.14),
        ),
        ArmPlacement(
            arm="up6", base_position=(0.90, 0.50, 0.0), base_yaw=np.pi,
            posture_hint=(0.66, 0.51, 0.63, -2.43, -0.33, -3.42),
        ),
    )
    box_center: Vector3 = (0.0, 0.0, 0.42)
    box: BoxSpec = BoxSpec()
    grasp: Literal["rigid", "frictional"] = "rigid"
    grasp_timeconst: float = Field(default=0.004, ge=0.001, le=0.1)
    pad_friction: float = Field(default=0.6, gt=0.0, le=2.0)
    pad_preload: float = Field(default=0.0002, ge=0.0, le=0.002, description="[m] pads pressed in at the start")
    wall: WallConfig | None = None
    mismatch: MismatchConfig = MismatchConfig()

    @model_validator(mode="after")
    def _arm0_on_minus_x(self) -> CellConfig:
        x0, x1 = self.arms[0].base_position[0], self.arms[1].base_position[0]
        if not x0 < self.box_center[0] < x1:
            raise ValueError("arms[0] must stand on the -x side of the box and arms[1] on the +x side")
        return self


def transform(rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a rotation and a position."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = position
    return t


class Cell:
    """The reference cell built from a CellConfig: MJCF text, arm specs, frames."""

    def __init__(self, config: CellConfig | None = None):
        self.config = config or CellConfig()
        self.specs: tuple[ArmSpec, ...] = tuple(arm_spec(p.arm) for p in self.config.arms)
        self.prefixes = tuple(f"{s.name}/" for s in self.specs)

    @property
    def box(self) -> BoxSpec:
        return self.config.box

    def world_T_base(self, k: int) -> np.ndarray:
        """Pose of arm k's mounting plate in the world."""
        p = self.config.arms[k]
        return transform(Rotation.from_euler("z", p.base_yaw).as_matrix(), np.array(p.base_position))

    def world_T_frame0(self, k: int) -> np.ndarray:
        """Pose of arm k's DH frame 0 (base height above the plate) in the world."""
        return self.world_T_base(k) @ transform(np.eye(3), np.array([0.0, 0.0, self.specs[k].base_height]))

    def flange_T_grasp(self, k: int) -> np.ndarray:
        """The claw: the grasp frame in the flange frame (DH frame 6)."""
        return transform(np.eye(3), np.array([0.0, 0.0, self.specs[k].claw.length]))

    def box_T_grasp(self, k: int) -> np.ndarray:
        """Grasp frame k on the box, in the box frame."""
        return transform(grasp_rotations()[k], grasp_positions(self.box)[k])

    def world_T_box_nominal(self) -> np.ndarray:
        return transform(np.eye(3), np.array(self.config.box_center))

    def grasp_ik(self, k: int, world_T_box: np.ndarray, q0: np.ndarray | None = None) -> np.ndarray:
        """Joint angles [rad] of arm k whose grasp frame meets the box's grasp frame k."""
        spec = self.specs[k]
        target = np.linalg.inv(self.world_T_frame0(k)) @ world_T_box @ self.box_T_grasp(k)
        hint = self.config.arms[k].posture_hint
        start = q0 if q0 is not None else (np.array(hint) if hint is not None else None)
        if start is not None:
            return solve_ik(spec.dh, target, start, spec.lower, spec.upper, tool=self.flange_T_grasp(k))
        front = (np.array([-1.2, -0.6, -1.2, -np.pi, -2.0, -np.pi]), np.array([1.2, 1.2, 1.2, np.pi, 2.0, np.pi]))
        return solve_ik_global(spec.dh, target, spec.lower, spec.upper, tool=self.flange_T_grasp(k), seed_box=front)

    @cached_property
    def q_nominal(self) -> tuple[np.ndarray, ...]:
        """Both arms' joint angles [rad] holding the box at its nominal pose.

        With the frictional grasp the pads start pad_preload into the box's faces, so that the box is
        gripped from the first step (like a box taken from a fixture) rather than falling until the
        squeeze builds up.
        """
        q = []
        for k in range(len(self.specs)):
            box = self.world_T_box_nominal()
            if self.config.grasp == "frictional":
                push = transform(np.eye(3), np.array([0.0, 0.0, self.config.pad_preload]))
                box = box @ self.box_T_grasp(k) @ push @ np.linalg.inv(self.box_T_grasp(k))
            q.append(self.grasp_ik(k, box))
        return tuple(q)

    def grasp_pose_world(self, k: int, q: np.ndarray) -> np.ndarray:
        """Arm k's grasp-frame pose in the world from its joint angles (DH model)."""
        spec = self.specs[k]
        return self.world_T_frame0(k) @ forward_kinematics(spec.dh, q, self.flange_T_grasp(k))

    def mjcf(self, timestep: float) -> str:
        """The whole cell as one MJCF document, physics step `timestep` [s]."""
        cfg = self.config
        frictional = cfg.grasp == "frictional"
        mm = cfg.mismatch
        arms = "\n".join(
            arm_body(spec, prefix, np.array(p.base_position), p.base_yaw, frictional_pads=frictional,
                     mass_scale=mm.link_mass_scale, friction_torque=mm.friction_share * spec.torque_limits)
            for spec, prefix, p in zip(self.specs, self.prefixes, cfg.arms)
        )
        defaults = "".join(arm_defaults(prefix, cfg.pad_friction) for prefix in self.prefixes)
        box = self.box
        box_class = 'contype="1" conaffinity="2" condim="4"' if frictional else 'contype="0" conaffinity="0"'
        grasp_sites = "\n".join(
            f'<site name="box/grasp{k}" pos="{fmt(grasp_positions(box)[k])}" '
            f'quat="{fmt(quat_wxyz(grasp_rotations()[k]))}"/>'
            for k in range(2)
        )
        welds = ""
        if not frictional:
            welds = "\n".join(
                f'<weld name="grasp{k}" site1="{prefix}grasp" site2="box/grasp{k}" '
                f'solref="{fmt(cfg.grasp_timeconst)} 1" solimp="0.99 0.999 0.001 0.5 2"/>'
                for k, prefix in enumerate(self.prefixes)
            )
        wall = ""
        if cfg.wall is not None:
            n = np.array(cfg.wall.normal)
            wall = (
                f'<geom name="wall" type="plane" size="0.4 0.4 0.01" pos="{fmt(cfg.wall.point)}" '
                f'zaxis="{fmt(n)}" contype="0" conaffinity="0" rgba="0.5 0.6 0.7 0.5"/>'
            )
        sensors = "\n".join(arm_sensors(spec, prefix) for spec, prefix in zip(self.specs, self.prefixes))
        actuators = "\n".join(arm_actuators(spec, prefix) for spec, prefix in zip(self.specs, self.prefixes))
        noslip = ' noslip_iterations="10"' if frictional else ""
        option = (
            f'<option timestep="{fmt(timestep)}" gravity="0 0 {fmt(-GRAVITY)}" integrator="implicitfast" '
            f'cone="elliptic" impratio="10"{noslip}>'
        )
        box_geom = (
            f'<geom name="box_geom" type="box" size="{fmt([box.half] * 3)}" density="0" {box_class} '
            f'friction="{fmt(cfg.pad_friction)} 0.01 0.0001" rgba="0.7 0.7 0.75 1"/>'
        )
        return f"""<mujoco model="tandem_cell">
<compiler angle="radian" autolimits="true"/>
{option}
<flag island="disable"{'' if frictional else ' contact="disable"'}/>
</option>
<default>{defaults}</default>
<worldbody>
<light pos="0 0 3" dir="0 0 -1"/>
<geom name="floor" type="plane" size="2 2 0.01" contype="0" conaffinity="0" rgba="0.8 0.8 0.8 1"/>
{arms}
<body name="box" pos="{fmt(cfg.box_center)}">
<freejoint name="box/free"/>
<inertial pos="0 0 0" mass="{fmt(box.mass)}" diaginertia="{fmt(box.inertia)}"/>
{box_geom}
<site name="box/center"/>
{grasp_sites}
</body>
{wall}
</worldbody>
<equality>
{welds}
</equality>
<actuator>
{actuators}
</actuator>
<sensor>
{sensors}
</sensor>
</mujoco>
"""
