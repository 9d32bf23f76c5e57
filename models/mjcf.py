"""MJCF generated from the arm specs: one source for MuJoCo and Pinocchio.

`arm_mjcf` is a single arm on its mounting plate (what each robot controller
loads into Pinocchio); `arm_body` is the same body tree, placed in a cell by
models.cell. Both come from the same function, so the controller's model and
the plant's arm cannot drift apart. Angles are radians; quaternions are MuJoCo's
[w, x, y, z].
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from models.arms import GRAVITY, ArmSpec, hollow_cylinder_inertia
from models.dh import fixed_part


def fmt(values) -> str:
    """Space-separated numbers with full precision (MJCF attribute text)."""
    return " ".join(repr(float(v)) for v in np.ravel(values))


def quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion [w, x, y, z]."""
    return Rotation.from_matrix(rotation).as_quat(scalar_first=True)


def _aligned_frame(direction: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is `direction` (unit)."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def link_inertial(spec: ArmSpec, i: int, mass_scale: float = 1.0) -> str:
    """<inertial> of link i (1-based): a hollow cylinder along its segment, full inertia in frame i.

    mass_scale multiplies mass and inertia (the plant's deliberate mismatch).
    """
    link = spec.links[i - 1]
    segment = spec.link_segment(i)
    length = np.linalg.norm(segment)
    if length < link.min_length:
        rot = np.eye(3)
        length = link.min_length
    else:
        rot = _aligned_frame(segment)
    principal = mass_scale * hollow_cylinder_inertia(link.mass, link.radius, link.wall, length)
    full = rot @ np.diag(principal) @ rot.T
    full_attr = fmt([full[0, 0], full[1, 1], full[2, 2], full[0, 1], full[0, 2], full[1, 2]])
    return f'<inertial pos="{fmt(spec.link_com(i))}" mass="{fmt(mass_scale * link.mass)}" fullinertia="{full_attr}"/>'


def _link_visual(spec: ArmSpec, i: int, prefix: str) -> str:
    link = spec.links[i - 1]
    segment = spec.link_segment(i)
    if np.linalg.norm(segment) < 1e-9:
        return (
            f'<geom name="{prefix}link{i}_geom" type="cylinder" size="{fmt(link.radius)} {fmt(0.5 * link.min_length)}" '
            f'class="{prefix}visual"/>'
        )
    return (
        f'<geom name="{prefix}link{i}_geom" type="capsule" fromto="0 0 0 {fmt(segment)}" '
        f'size="{fmt(0.6 * link.radius)}" class="{prefix}visual"/>'
    )


def arm_body(
    spec: ArmSpec,
    prefix: str,
    base_pos: np.ndarray,
    base_yaw: float,
    frictional_pads: bool = False,
    mass_scale: float = 1.0,
    friction_torque: np.ndarray | None = None,
) -> str:
    """The arm's body tree as MJCF text: base plate, links 1..6, flange site, claw, grasp site.

    mass_scale (links only) and friction_torque [N m] per joint (Coulomb,
    MuJoCo's frictionloss) are the plant's mismatch against the controllers'
    models; the defaults are the nominal arm.

    The claw is welded to link 6 (no joint); the force/torque sensor site sits at
    the flange, on the claw body, so MuJoCo's force and torque sensors read the
    wrench that link 6 exerts on the claw.
    """
    n = spec.dof
    base_quat = quat_wxyz(Rotation.from_euler("z", base_yaw).as_matrix())
    parts = [
        f'<body name="{prefix}base" pos="{fmt(base_pos)}" quat="{fmt(base_quat)}">',
        f'<geom name="{prefix}base_geom" type="cylinder" pos="0 0 {fmt(0.5 * spec.base_height)}" '
        f'size="{fmt(spec.links[0].radius)} {fmt(0.5 * spec.base_height)}" class="{prefix}visual"/>',
        f'<site name="{prefix}frame0" pos="0 0 {fmt(spec.base_height)}"/>',
    ]
    for i, row in enumerate(spec.dh, start=1):
        position, rotation = fixed_part(row)
        if i == 1:
            position = position + np.array([0.0, 0.0, spec.base_height])
        lo, hi = spec.lower[i - 1], spec.upper[i - 1]
        tau = spec.torque_limits[i - 1]
        parts += [
            f'<body name="{prefix}link{i}" pos="{fmt(position)}" quat="{fmt(quat_wxyz(rotation))}">',
            f'<joint name="{prefix}j{i}" type="hinge" axis="0 0 1" range="{fmt(lo)} {fmt(hi)}" limited="true" '
            f'armature="{fmt(spec.armature[i - 1])}" damping="{fmt(spec.damping[i - 1])}" '
            f'frictionloss="{fmt(0.0 if friction_torque is None else friction_torque[i - 1])}" '
            f'actuatorfrcrange="{fmt(-tau)} {fmt(tau)}" actuatorfrclimited="true"/>',
            link_inertial(spec, i, mass_scale),
            _link_visual(spec, i, prefix),
        ]
    claw = spec.claw
    pad_thickness = 0.008
    pad_class = f"{prefix}pad" if frictional_pads else f"{prefix}visual"
    claw_inertia = claw.mass / 12.0 * np.array(
        [
            4 * claw.half_width**2 + claw.length**2,
            4 * claw.half_width**2 + claw.length**2,
            8 * claw.half_width**2,
        ]
    )
    parts += [
        f'<site name="{prefix}flange"/>',
        f'<body name="{prefix}claw">',
        f'<site name="{prefix}ft_sensor"/>',
        f'<inertial pos="0 0 {fmt(0.5 * claw.length)}" mass="{fmt(claw.mass)}" diaginertia="{fmt(claw_inertia)}"/>',
        f'<geom name="{prefix}claw_geom" type="box" pos="0 0 {fmt(0.5 * (claw.length - pad_thickness))}" '
        f'size="{fmt(claw.half_width)} {fmt(claw.half_width)} {fmt(0.5 * (claw.length - pad_thickness))}" '
        f'class="{prefix}visual"/>',
        f'<geom name="{prefix}pad" type="box" pos="0 0 {fmt(claw.length - 0.5 * pad_thickness)}" '
        f'size="{fmt(claw.pad_half_size)} {fmt(claw.pad_half_size)} {fmt(0.5 * pad_thickness)}" class="{pad_class}"/>',
        f'<site name="{prefix}grasp" pos="0 0 {fmt(claw.length)}"/>',
        "</body>",
    ]
    parts += ["</body>"] * n
    parts.append("</body>")
    return "\n".join(parts)


def arm_defaults(prefix: str, pad_friction: float = 0.6) -> str:
    """Default classes for an arm: visual-only geoms, and the claw pads when frictional."""
    return (
        f'<default class="{prefix}visual"><geom contype="0" conaffinity="0" density="0" group="1" '
        f'rgba="0.9 0.5 0.1 1"/></default>'
        f'<default class="{prefix}pad"><geom contype="2" conaffinity="1" density="0" condim="4" '
        f'friction="{fmt(pad_friction)} 0.01 0.0001" solref="0.004 1" rgba="0.2 0.2 0.2 1"/></default>'
    )


def arm_actuators(spec: ArmSpec, prefix: str) -> str:
    """One direct-torque motor per joint, limited to the arm's torque limits [N m]."""
    lines = []
    for i in range(1, spec.dof + 1):
        tau = spec.torque_limits[i - 1]
        lines.append(
            f'<motor name="{prefix}motor{i}" joint="{prefix}j{i}" gear="1" '
            f'ctrlrange="{fmt(-tau)} {fmt(tau)}" ctrllimited="true"/>'
        )
    return "\n".join(lines)


def arm_sensors(spec: ArmSpec, prefix: str) -> str:
    """Encoders (position, velocity) per joint, then the wrist force/torque sensor: one block per arm."""
    lines = [f'<jointpos name="{prefix}q{i}" joint="{prefix}j{i}"/>' for i in range(1, spec.dof + 1)]
    lines += [f'<jointvel name="{prefix}dq{i}" joint="{prefix}j{i}"/>' for i in range(1, spec.dof + 1)]
    lines += [
        f'<force name="{prefix}ft_force" site="{prefix}ft_sensor"/>',
        f'<torque name="{prefix}ft_torque" site="{prefix}ft_sensor"/>',
    ]
    return "\n".join(lines)


def arm_mjcf(spec: ArmSpec, timestep: float = 0.001) -> str:
    """A single arm on its mounting plate at the origin: the controller's model."""
    prefix = f"{spec.name}/"
    return f"""<mujoco model="{spec.name}">
<compiler angle="radian" autolimits="true"/>
<option timestep="{fmt(timestep)}" gravity="0 0 {fmt(-GRAVITY)}" integrator="implicitfast"/>
<default>{arm_defaults(prefix)}</default>
<worldbody>
{arm_body(spec, prefix, np.zeros(3), 0.0)}
</worldbody>
<actuator>
{arm_actuators(spec, prefix)}
</actuator>
<sensor>
{arm_sensors(spec, prefix)}
</sensor>
</mujoco>
"""
