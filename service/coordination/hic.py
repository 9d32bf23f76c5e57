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
eq. (1), with S = 0 eq. (2). The cycle is a CasADi graph (`step_sx`), which the
coordination service fuses into its own; `update` evaluates it on numpy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from service.codegen.layout import Layout
from service.codegen.symbolic import Compiled, make_pose, pose_sx, rotation_sx, rows_flat, so3_exp, so3_log
from service.coordination.force_estimation import momentum_sx, object_bias_sx, world_inertia_sx
from service.coordination.planner import Reference


@dataclass(frozen=True)
class HICOutput:
    """The expected motion (pose 4x4, twist, acceleration) and the driving wrench F_o^d [N; N m]."""

    pose: np.ndarray
    twist: np.ndarray
    acceleration: np.ndarray
    wrench: np.ndarray


def expected_acceleration(S, mass, damping, stiffness, ref_acc, ref_twist, pose_error, twist, env_command,
                          env_estimate):
    """Eq. (4). mass, damping, stiffness: the diagonals of M^d, B^d, K^d; pose_error = r_o^d - r_o (6).

    S: the selection matrix, or its diagonal. env_command (F_d) and env_estimate (F_e) are wrenches on the
    object (see the module's sign convention). Elementwise arithmetic only: numpy arrays or CasADi vectors.
    """
    s = np.diagonal(S) if isinstance(S, np.ndarray) and S.ndim == 2 else S
    drive = env_estimate - (1.0 - s) * env_command + damping * (s * ref_twist - twist) + stiffness * (s * pose_error)
    return s * ref_acc + drive / mass


REFERENCE = Layout((("position", 3), ("velocity", 3), ("acceleration", 3), ("rotation", 9), ("angular_velocity", 3),
                    ("angular_acceleration", 3), ("env_force", 6)), "reference")
"""A Reference as the graphs take it, its fields' names and units: position [m], velocity, acceleration,
rotation (row by row), angular velocity [rad/s] and acceleration, the commanded environment force F_d [N; N m]."""


def reference_flat(ref: Reference) -> np.ndarray:
    """A Reference's numbers in the graphs' order (REFERENCE)."""
    return REFERENCE.concatenate(**{name: getattr(ref, name) for name in REFERENCE.names})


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
        self.pose_s = np.eye(4)
        self.twist_s = np.zeros(6)
        self.last_error = np.zeros(6)  # r_o^d - r_o of the last update [m, rad]
        sym = ca.SX.sym
        ref, pose, twist = sym("reference", REFERENCE.size), sym("pose", 16), sym("twist", 6)
        env, pose_s, twist_s = sym("env_estimate", 6), sym("pose_s", 16), sym("twist_s", 6)
        outs = self.step_sx(ref, pose_sx(pose), twist, env, pose_sx(pose_s), twist_s)
        self._step = Compiled(ca.Function("hic", [ref, pose, twist, env, pose_s, twist_s],
                                          [rows_flat(outs[0]), *outs[1:]]))

    def reset(self, pose: np.ndarray, twist: np.ndarray | None = None) -> None:
        """Start the expected motion at the object's current state."""
        self.pose_s = np.array(pose, dtype=float)
        self.twist_s = np.zeros(6) if twist is None else np.array(twist, dtype=float)

    def step_sx(self, ref, pose, twist, env_estimate, pose_s, twist_s, dt=None) -> tuple:
        """One cycle as a graph: (pose_s' 4x4, twist_s', acceleration, F_o^d, r_o^d - r_o).

        ref: REFERENCE's numbers; pose, pose_s: 4x4; twist, twist_s, env_estimate: 6; dt [s]: the time
        this cycle integrates over (None: one period; more when the service skipped ticks).
        """
        rotation, r = pose[:3, :3], REFERENCE.split(ref)
        error = ca.vertcat(r["position"] - pose[:3, 3], so3_log(rotation_sx(r["rotation"]) @ rotation.T))
        ref_twist = ca.vertcat(r["velocity"], r["angular_velocity"])
        ref_acc = ca.vertcat(r["acceleration"], r["angular_acceleration"])
        acc = expected_acceleration(ca.DM(np.diagonal(self.S)), ca.DM(self.m_d), ca.DM(self.b_d), ca.DM(self.k_d),
                                    ref_acc, ref_twist, error, twist, r["env_force"], env_estimate)  # eq. (4)
        dt = self.period if dt is None else dt
        new_twist = twist_s + dt * acc  # eq. (3), integrated once ...
        new_pose = make_pose(so3_exp(dt * new_twist[3:]) @ pose_s[:3, :3],
                             pose_s[:3, 3] + dt * new_twist[:3])  # ... twice
        inertia = world_inertia_sx(rotation, self.inertia_body)
        wrench = (momentum_sx(self.mass, inertia, acc) + object_bias_sx(self.mass, inertia, twist[3:])
                  - env_estimate)  # eq. (8)
        return new_pose, new_twist, acc, wrench, error

    def update(self, ref: Reference, pose: np.ndarray, twist: np.ndarray, env_estimate: np.ndarray) -> HICOutput:
        """One cycle: eq. (4), its integration, and eq. (8)."""
        pose_s, twist_s, acc, wrench, error = self._step(reference_flat(ref), pose, twist, env_estimate, self.pose_s,
                                                         self.twist_s)
        self.commit(pose_s.reshape(4, 4), twist_s, error)
        return HICOutput(self.pose_s, self.twist_s.copy(), acc, wrench)

    def commit(self, pose_s: np.ndarray, twist_s: np.ndarray, error: np.ndarray) -> None:
        """Take a cycle's new expected motion and error (from `update`, or from a graph it was fused into)."""
        self.pose_s, self.twist_s, self.last_error = pose_s, twist_s, error
