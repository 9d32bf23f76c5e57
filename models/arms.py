"""The two arms, Motoman UP6 and SV3X: kinematic facts and every estimate, in one place.

Kinematics and joint limits are the firm data of docs/architecture.md. Masses,
inertias, armature, damping and the claws are estimates (the manufacturer
publishes none); the reasoning for each is written beside its number so that
identified values can replace them later without hunting. Torque limits are
not stored: `torque_limits` derives them from the rated payload at full reach
plus the link masses (see its docstring).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from models.dh import DHRow, frames
from models.errors import ModelError

GRAVITY = 9.81
"""Standard gravity used everywhere in tandem [m/s^2]."""

TORQUE_SAFETY_FACTOR = 2.0
"""Ratio of a joint's torque limit to its worst static gravity torque.

Industrial arms are sized to accelerate the rated payload, not only to hold
it; a factor of 2 over the worst static load is the usual sizing margin.
"""

PAYLOAD_OFFSET = 0.10
"""Rated payload's centre of mass off the flange axis [m], as in payload diagrams.

Without it the wrist roll joint would see no static load at all.
"""


@dataclass(frozen=True)
class LinkEstimate:
    """Estimated link as a hollow cylinder along its main segment.

    mass [kg]; radius [m] of the outer shell; wall [m] thickness of the shell.
    For a link whose segment is short (a wrist link) the cylinder lies along
    its joint axis with length `min_length` [m].
    """

    mass: float
    radius: float
    wall: float
    min_length: float = 0.08


@dataclass(frozen=True)
class ClawEstimate:
    """The claw bolted to the flange: a block from the flange to the grasp face.

    mass [kg]; length [m] from the flange (DH frame 6) to the grasp face along
    the flange z axis; half-width [m] of its square section; pad half-size [m].
    """

    mass: float
    length: float
    half_width: float
    pad_half_size: float


@dataclass(frozen=True)
class ArmSpec:
    """Everything tandem knows or assumes about one arm model."""

    name: str
    dh: tuple[DHRow, ...]
    base_height: float  # mounting plate to DH frame 0 [m]
    lower_deg: tuple[float, ...]
    upper_deg: tuple[float, ...]
    rated_payload: float  # [kg]
    base_mass: float  # fixed base, not part of the dynamics [kg]
    links: tuple[LinkEstimate, ...]
    armature: tuple[float, ...]  # reflected rotor inertia [kg m^2]
    damping: tuple[float, ...]  # viscous joint damping [N m s/rad]
    claw: ClawEstimate

    @property
    def lower(self) -> np.ndarray:
        """Lower joint limits [rad]."""
        return np.radians(self.lower_deg)

    @property
    def upper(self) -> np.ndarray:
        """Upper joint limits [rad]."""
        return np.radians(self.upper_deg)

    @property
    def dof(self) -> int:
        return len(self.dh)

    @property
    def total_mass(self) -> float:
        """Base, links and claw [kg]."""
        return self.base_mass + sum(link.mass for link in self.links) + self.claw.mass

    def link_segment(self, i: int) -> np.ndarray:
        """Origin of DH frame i+1 in frame i [m] (the link's main segment), i = 1..n.

        For the last link (no frame n+1) the segment is the claw's reach.
        """
        if i < self.dof:
            row = self.dh[i]
            return np.array([row.a, -np.sin(row.alpha) * row.d, np.cos(row.alpha) * row.d])
        return np.array([0.0, 0.0, 0.0])

    def link_com(self, i: int) -> np.ndarray:
        """Centre of mass of link i in its DH frame i [m]: the middle of its segment."""
        return 0.5 * self.link_segment(i)

    @cached_property
    def torque_limits(self) -> np.ndarray:
        """Joint torque limits [N m], derived, not published.

        For joint j: TORQUE_SAFETY_FACTOR * g * max over configurations of the
        sum over the masses beyond joint j (links, claw, rated payload at the
        grasp face and PAYLOAD_OFFSET off the flange axis) of mass * distance from joint j's axis. The maximum of that
        lever-arm sum is the worst static gravity torque (reached when the axis
        is horizontal and the arm stretched); it is found over a fixed set of
        joint configurations. Joint 1's axis is always vertical, so gravity
        never loads it; it is sized like the others for acceleration.
        """
        rng = np.random.default_rng(20240613)  # fixed: the limits are part of the model
        samples = rng.uniform(self.lower, self.upper, size=(400, self.dof))
        worst = np.zeros(self.dof)
        for q in samples:
            fs = frames(self.dh, q)
            masses = []
            for i in range(1, self.dof + 1):
                com = fs[i][:3, :3] @ self.link_com(i) + fs[i][:3, 3]
                masses.append((i, self.links[i - 1].mass, com))
            payload = np.array([PAYLOAD_OFFSET, 0.0, self.claw.length])
            tip = fs[-1][:3, :3] @ payload + fs[-1][:3, 3]
            claw_com = fs[-1][:3, :3] @ np.array([0.0, 0.0, 0.5 * self.claw.length]) + fs[-1][:3, 3]
            masses.append((self.dof, self.claw.mass, claw_com))
            masses.append((self.dof, self.rated_payload, tip))
            for j in range(self.dof):
                axis = fs[j + 1][:3, 2]
                origin = fs[j + 1][:3, 3]
                moment = 0.0
                for link_index, mass, point in masses:
                    if link_index < j + 1:
                        continue
                    r = point - origin
                    moment += mass * np.linalg.norm(r - axis * (axis @ r))
                worst[j] = max(worst[j], moment)
        return TORQUE_SAFETY_FACTOR * GRAVITY * worst


def _check_spec(spec: ArmSpec) -> ArmSpec:
    n = spec.dof
    for field in ("lower_deg", "upper_deg", "links", "armature", "damping"):
        if len(getattr(spec, field)) != n:
            raise ModelError(f"{spec.name}.{field} must have {n} entries")
    if np.any(spec.lower >= spec.upper):
        raise ModelError(f"{spec.name}: every lower joint limit must be below the upper one")
    return spec


_PI = np.pi

# UP6: about 130 kg in all (docs/architecture.md). The fixed base and the S turret carry
# the heavy S and L motors; the lower arm (570 mm, cast) is the next heaviest;
# the U housing carries the U motor and the three wrist motors; the forearm
# (640 mm) is a lighter tube; wrist links are small. Radii follow the visible
# casting sizes (about 0.2 m for the lower arm, 0.1 m for the forearm); walls
# of cast aluminium about 8-10 mm. Armature: rotor inertia about 1e-4 kg m^2
# through gear ratios of 100-150 reflects to about 1-2 kg m^2 on the main axes.
UP6 = _check_spec(
    ArmSpec(
        name="up6",
        dh=(
            DHRow(0.0, 0.0, 0.0, 0.0),
            DHRow(-_PI / 2, 0.150, 0.0, -_PI / 2),
            DHRow(0.0, 0.570, 0.0, 0.0),
            DHRow(-_PI / 2, 0.130, 0.640, 0.0),
            DHRow(_PI / 2, 0.0, 0.0, _PI / 2),
            DHRow(-_PI / 2, 0.0, 0.095, 0.0),
        ),
        base_height=0.450,
        lower_deg=(-170.0, -90.0, -170.0, -180.0, -135.0, -350.0),
        upper_deg=(170.0, 155.0, 190.0, 180.0, 135.0, 350.0),
        rated_payload=6.0,
        base_mass=35.0,
        links=(
            LinkEstimate(mass=35.0, radius=0.16, wall=0.012, min_length=0.30),
            LinkEstimate(mass=25.0, radius=0.10, wall=0.010),
            LinkEstimate(mass=20.0, radius=0.09, wall=0.010, min_length=0.20),
            LinkEstimate(mass=10.0, radius=0.06, wall=0.008),
            LinkEstimate(mass=3.0, radius=0.05, wall=0.006, min_length=0.10),
            LinkEstimate(mass=0.5, radius=0.04, wall=0.005, min_length=0.02),
        ),
        armature=(1.5, 1.5, 0.8, 0.12, 0.10, 0.05),
        damping=(4.0, 4.0, 2.0, 0.3, 0.3, 0.1),
        claw=ClawEstimate(mass=0.6, length=0.10, half_width=0.03, pad_half_size=0.03),
    )
)

# SV3X: about 30 kg in all, the same layout at about half the size and a
# quarter of the mass; aluminium walls about 5 mm. Its gears reflect about a
# fifth of the UP6's armature.
SV3X = _check_spec(
    ArmSpec(
        name="sv3x",
        dh=(
            DHRow(0.0, 0.0, 0.0, 0.0),
            DHRow(-_PI / 2, 0.150, 0.0, -_PI / 2),
            DHRow(0.0, 0.260, 0.0, 0.0),
            DHRow(-_PI / 2, 0.060, 0.260, 0.0),
            DHRow(_PI / 2, 0.0, 0.0, 0.0),
            DHRow(-_PI / 2, 0.0, 0.090, 0.0),
        ),
        base_height=0.300,
        lower_deg=(-170.0, -45.0, -70.0, -180.0, -135.0, -350.0),
        upper_deg=(170.0, 150.0, 190.0, 180.0, 135.0, 350.0),
        rated_payload=3.0,
        base_mass=8.0,
        links=(
            LinkEstimate(mass=7.0, radius=0.10, wall=0.008, min_length=0.20),
            LinkEstimate(mass=5.0, radius=0.06, wall=0.006),
            LinkEstimate(mass=5.0, radius=0.06, wall=0.006, min_length=0.14),
            LinkEstimate(mass=3.0, radius=0.04, wall=0.005),
            LinkEstimate(mass=1.2, radius=0.035, wall=0.004, min_length=0.07),
            LinkEstimate(mass=0.3, radius=0.03, wall=0.004, min_length=0.02),
        ),
        armature=(0.3, 0.3, 0.16, 0.025, 0.02, 0.01),
        damping=(1.0, 1.0, 0.5, 0.1, 0.1, 0.05),
        claw=ClawEstimate(mass=0.4, length=0.10, half_width=0.025, pad_half_size=0.03),
    )
)

ARMS: dict[str, ArmSpec] = {"up6": UP6, "sv3x": SV3X}


def arm_spec(name: str) -> ArmSpec:
    """The spec of arm `name` (up6 or sv3x); a clear error otherwise."""
    try:
        return ARMS[name.lower()]
    except KeyError:
        raise ModelError(f"unknown arm {name!r}: expected one of {', '.join(ARMS)}") from None


def hollow_cylinder_inertia(mass: float, radius: float, wall: float, length: float) -> np.ndarray:
    """Principal inertia [kg m^2] (about x, y, z) of a hollow cylinder along z, at its centre."""
    r_in = max(radius - wall, 0.0)
    izz = 0.5 * mass * (radius**2 + r_in**2)
    ixx = mass * (3.0 * (radius**2 + r_in**2) + length**2) / 12.0
    return np.array([ixx, ixx, izz])
