"""Grasp geometry for N arms holding one rigid object: the grasp matrix W and the internal-force map.

Wrenches are [force; torque] in world axes; an arm's grasp wrench F_Ci acts at
its grasp point p_i, the object wrench at the object's centre of mass p_o.

Internal forces follow the virtual-linkage idea of Uchiyama and Dauchez: for
each neighbouring pair of grasps (i, i+1) the internal wrench is half the
difference of their wrenches, [ (f_i - f_j) / 2 ; (m_i - m_j) / 2 ]. These
6(N-1) components span exactly the null space of W, and the distribution that
shares every wrench equally has none of them: a rigid-body motion of the
object squeezes nothing. Of each pair's internal force, the component along
the line between the grasps is the squeeze (positive: the claws push the
object together).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

_IDENTITY6 = np.eye(6)


def skew(v: np.ndarray) -> np.ndarray:
    """Matrix [v]x with [v]x w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def grasp_matrix(grasp_points: np.ndarray, center: np.ndarray) -> np.ndarray:
    """W (6 x 6N): object wrench at `center` [m] from the grasp wrenches at `grasp_points` (N x 3) [m]."""
    n = len(grasp_points)
    w = _identity_row(n).copy()  # force rows sum the forces, torque rows the torques ...
    cx, cy, cz = (float(v) for v in center)
    for i, (px, py, pz) in enumerate(np.asarray(grasp_points).tolist()):
        x, y, z, c = px - cx, py - cy, pz - cz, 6 * i  # ... and the forces' moments about the centre, [r]x
        w[3, c + 1], w[3, c + 2] = -z, y
        w[4, c], w[4, c + 2] = z, -x
        w[5, c], w[5, c + 1] = -y, x
    return w


@lru_cache(maxsize=16)
def _identity_row(n: int) -> np.ndarray:
    return np.tile(_IDENTITY6, n)


def internal_map(n_arms: int) -> np.ndarray:
    """E# (6(N-1) x 6N): the internal wrenches of neighbouring pairs, half the differences."""
    e = np.zeros((6 * (n_arms - 1), 6 * n_arms))
    for k in range(n_arms - 1):
        e[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] = 0.5 * np.eye(6)
        e[6 * k : 6 * k + 6, 6 * k + 6 : 6 * k + 12] = -0.5 * np.eye(6)
    return e


def internal_basis(grasp_points: np.ndarray) -> np.ndarray:
    """E (6N x 6(N-1)): grasp wrenches with zero object wrench whose internal wrenches (E# E) are the identity.

    Built as the solution of [W; E#] E = [0; I], so W E = 0 exactly.
    """
    n = len(grasp_points)
    w = grasp_matrix(grasp_points, np.zeros(3))
    stacked = np.vstack([w, internal_map(n)])
    rhs = np.vstack([np.zeros((6, 6 * (n - 1))), np.eye(6 * (n - 1))])
    return np.linalg.solve(stacked, rhs)


def squeeze_directions(grasp_points: np.ndarray) -> np.ndarray:
    """Unit vectors (N-1 x 3) from grasp i to grasp i+1: the squeeze axis of each pair."""
    d = grasp_points[1:] - grasp_points[:-1]
    return d / np.sqrt(np.einsum("kj,kj->k", d, d))[:, None]
