"""Object hybrid impedance controller: the paper's eqs. (3), (4) and (8).

Sign convention. In tandem F_e and F_d are always the environment's wrench
ON the object (what eq. 7 estimates and eq. 8 uses). The paper's impedance
equations (1)-(4) and (9) read F_e as the force the object exerts on the
environment (F_e = k_e r_o with r_o the penetration), which is minus ours; so
eq. (4) is implemented as

    ddr_o^s = S ddr_o^d + (M^d)^-1 [ F_e - (I - S) F_d + B^d (S dr_o^d - dr_o) + K^d S (r_o^d - r_o) ],

which is the paper's eq. (4) with F -> -F. In a force direction the object
then moves into the wall until the wall pushes back F_d (eq. 2); in a
position direction it yields to a push (eq. 1).

Each cycle, from the reference (r_o^d and its rates, F_d), the object's
synthesized state and the estimate of F_e, eq. (4) gives the expected
acceleration,
integrated once and twice into dr_o^s and r_o^s (orientation on SO(3)), and
eq. (8) the driving wrench F_o^d = M_o ddr_o^s + C_o - F_e. Position errors
in the rotational directions are log(R_d R^T) (world axes). With S = I this is
eq. (1), with S = 0 eq. (2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.so3 import exp, rotation_error
from service.force_estimation import is_isotropic, object_bias, object_inertia_times, world_inertia
from service.planner import Reference


@dataclass(frozen=True)
class HICOutput:
    """The expected motion (pose 4x4, twist, acceleration) and the driving wrench F_o^d [N; N m]."""

    pose: np.ndarray
    twist: np.ndarray
    acceleration: np.ndarray
    wrench: np.ndarray


def expected_acceleration(S: np.ndarray, mass: np.ndarray, damping: np.ndarray, stiffness: np.ndarray,
                          ref_acc: np.ndarray, ref_twist: np.ndarray, pose_error: np.ndarray, twist: np.ndarray,
                          env_command: np.ndarray, env_estimate: np.ndarray) -> np.ndarray:
    """Eq. (4). mass, damping, stiffness: the diagonals of M^d, B^d, K^d; pose_error = r_o^d - r_o (6).

    env_command (F_d) and env_estimate (F_e) are wrenches on the object (see the module's sign convention).
    """
    s = np.diagonal(S)  # S is diagonal (the selection matrix)
    drive = env_estimate - (1.0 - s) * env_command + damping * (s * ref_twist - twist) + stiffness * (s * pose_error)
    return s * ref_acc + drive / mass


class HybridImpedanceController:
    """Eqs. (3), (4), (8) for a rigid object of `mass` [kg] and body inertia `inertia_body` [kg m^2]."""

    def __init__(self, period: float, S: np.ndarray, target_mass, target_damping, target_stiffness,
                 mass: float, inertia_body: np.ndarray):
        self.period = period
        self.S = np.asarray(S, dtype=float)
        self.m_d = np.asarray(target_mass, dtype=float)
        self.b_d = np.asarray(target_damping, dtype=float)
        self.k_d = np.asarray(target_stiffness, dtype=float)
        self.mass = mass
        self.inertia_body = np.asarray(inertia_body, dtype=float)
        self._isotropic = is_isotropic(self.inertia_body)
        self._s = np.diagonal(self.S).tolist()
        self._m, self._b, self._k = self.m_d.tolist(), self.b_d.tolist(), self.k_d.tolist()
        self.pose_s = np.eye(4)
        self.twist_s = np.zeros(6)
        self.last_error = np.zeros(6)  # r_o^d - r_o of the last update [m, rad]

    def reset(self, pose: np.ndarray, twist: np.ndarray | None = None) -> None:
        """Start the expected motion at the object's current state."""
        self.pose_s = np.array(pose, dtype=float)
        self.twist_s = np.zeros(6) if twist is None else np.array(twist, dtype=float)

    def update(self, ref: Reference, pose: np.ndarray, twist: np.ndarray, env_estimate: np.ndarray) -> HICOutput:
        """One cycle: eq. (4), its integration, and eq. (8)."""
        error = np.empty(6)
        error[:3] = ref.position - pose[:3, 3]
        error[3:] = rotation_error(ref.rotation, pose[:3, :3])
        self.last_error = error
        # eq. (4) per direction, on Python floats (expected_acceleration is the same on arrays)
        ref_acc = [*ref.acceleration.tolist(), *ref.angular_acceleration.tolist()]
        ref_twist = [*ref.velocity.tolist(), *ref.angular_velocity.tolist()]
        acc = np.array([
            s * a + (fe - (1.0 - s) * fd + b * (s * rv - v) + k * (s * e)) / m
            for s, m, b, k, a, rv, e, v, fd, fe in zip(self._s, self._m, self._b, self._k, ref_acc, ref_twist,
                                                       error.tolist(), twist.tolist(), ref.env_force.tolist(),
                                                       env_estimate.tolist())
        ])
        dt = self.period
        self.twist_s = self.twist_s + dt * acc
        pose_s = self.pose_s.copy()
        pose_s[:3, 3] += dt * self.twist_s[:3]
        pose_s[:3, :3] = exp(dt * self.twist_s[3:]) @ pose_s[:3, :3]
        self.pose_s = pose_s
        inertia = world_inertia(pose[:3, :3], self.inertia_body, self._isotropic)
        wrench = object_inertia_times(self.mass, inertia, acc) + object_bias(self.mass, inertia, twist[3:]) - env_estimate
        return HICOutput(pose_s, self.twist_s.copy(), acc, wrench)
