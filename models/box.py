"""The carried object: the paper's hollow aluminium cube, and its two grasp frames."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

ALUMINIUM_DENSITY = 2700.0
"""[kg/m^3]"""


@dataclass(frozen=True)
class BoxSpec:
    """A hollow cube of side `side` [m] and mass `mass` [kg] with uniform walls."""

    side: float = 0.130
    mass: float = 1.30
    density: float = ALUMINIUM_DENSITY

    @property
    def half(self) -> float:
        """Half the side [m]: the distance from the centre to a grasped face."""
        return 0.5 * self.side

    @property
    def wall(self) -> float:
        """Wall thickness [m] that gives `mass` at `density` (about 5.1 mm for the paper's box, the default)."""
        a = self.side
        solid = self.density * a**3
        if self.mass >= solid:
            return 0.5 * a
        return brentq(lambda t: self.density * (a**3 - (a - 2.0 * t) ** 3) - self.mass, 0.0, 0.5 * a)

    @property
    def inertia(self) -> np.ndarray:
        """Principal inertia about the centre [kg m^2]: the solid cube minus its hollow.

        A solid cube of side s and mass M has I = M s^2 / 6 about each axis.
        """
        a, b = self.side, self.side - 2.0 * self.wall
        i = self.density * (a**5 - b**5) / 6.0
        return np.full(3, i)


def grasp_rotations() -> tuple[np.ndarray, np.ndarray]:
    """Rotations of the two grasp frames in the box frame: on the -x face, then the +x face.

    Each grasp frame's z axis points into the box (the claw pushes along it).
    Its x axis points along the box's -z on the -x face and along +z on the +x
    face: the roll about the tool axis at which each arm's wrist meets the face
    with its roll and twist joints near zero.
    """
    minus_x_face = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    plus_x_face = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    return minus_x_face, plus_x_face


def grasp_positions(box: BoxSpec) -> tuple[np.ndarray, np.ndarray]:
    """Positions [m] of the two grasp frames in the box frame (centres of the -x and +x faces)."""
    return np.array([-box.half, 0.0, 0.0]), np.array([box.half, 0.0, 0.0])
