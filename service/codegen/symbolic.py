"""The service's arithmetic as CasADi SX graphs, and how they are evaluated: one C call per graph.

The coordination blocks (synthesizers, HIC, F_e estimators, internal-force PI, decomposer) write
their equations once, on CasADi SX symbols; each block's numeric interface evaluates its own graph,
and the coordination service evaluates all of them fused into one function per cycle. CasADi's
ordinary call spends most of its time converting its arguments; its buffer interface, used here, costs
little more than the graph's own instructions (docs/performance.md).

Conventions: every input and output is a dense column vector; a 4x4 pose travels as its 16 entries
row by row (numpy's order: `pose.ravel()`), a 3x3 rotation as its 9.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from service.codegen.native_code import native_enabled, shared_library

SX = ca.SX


def native(function: ca.Function) -> ca.Function:
    """`function` compiled to machine code with the system's C compiler (once: the library is cached by its
    source's hash), or `function` itself where there is no compiler (`TANDEM_NATIVE=0` asks for that). Same
    numbers either way; the compiled one evaluates much faster."""
    if not native_enabled():
        return function
    with tempfile.TemporaryDirectory(prefix="tandem_native_") as tmp:
        generator = ca.CodeGenerator(f"{function.name()}.c")
        generator.add(function)
        source = Path(generator.generate(tmp + os.sep)).read_text()
    library = shared_library(function.name(), source)
    if library is None:
        return function  # a compiler that cannot build this: evaluate in CasADi instead
    return ca.external(function.name(), str(library))


class Compiled:
    """A CasADi function evaluated through its buffer interface: numpy vectors in, numpy vectors out.

    A one-input function keeps its input vector bound to the buffer: `evaluate_parts` writes the parts into
    it and evaluates, with no binding per call (binding costs more than a small graph's evaluation).
    `tail`: the input's last numbers, written once and kept (constants of the caller's); `evaluate_parts`
    then fills the rest.
    """

    def __init__(self, function: ca.Function, tail: np.ndarray | None = None):
        self.function = function
        self._buffer, self._evaluate = function.buffer()
        self._sizes = [function.nnz_in(i) for i in range(function.n_in())]
        self.outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        for i, out in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(out))
        self._input = np.zeros(self._sizes[0]) if len(self._sizes) == 1 else None
        self.head = self._input
        """The bound input's numbers the caller fills (all but the tail); `run()` then evaluates on them."""
        if tail is not None:
            if self._input is None or not 0 < len(tail) <= self._input.size:
                raise ValueError(f"{function.name()}: a tail of {len(tail)} numbers needs one input at least as long")
            self._input[self._input.size - len(tail) :] = tail
            self.head = self._input[: self._input.size - len(tail)]
        self._bind_input()

    def run(self) -> None:
        """Evaluate on the bound input as it is now, into `outputs` (for a caller that fills `head` itself).
        A method, not the buffer's evaluator handed out: that holds a bare pointer to a buffer that dies with
        this object."""
        self._evaluate()

    def _bind_input(self) -> None:
        if self._input is not None:
            self._buffer.set_arg(0, memoryview(self._input))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        """Evaluate; fresh copies of the outputs. Each argument is flattened row by row."""
        if len(args) != len(self._sizes):
            raise ValueError(f"{self.function.name()}: expected {len(self._sizes)} inputs, got {len(args)}")
        keep = []
        for i, (arg, size) in enumerate(zip(args, self._sizes)):
            flat = np.ascontiguousarray(arg, dtype=float).ravel()
            if flat.size != size:
                raise ValueError(f"{self.function.name()}: input {self.function.name_in(i)} has {flat.size} "
                                 f"numbers, expected {size}")
            keep.append(flat)  # alive until the evaluation is done
            self._buffer.set_arg(i, memoryview(flat))
        try:
            self._evaluate()
        finally:
            self._bind_input()
        return [out.copy() for out in self.outputs]

    def evaluate_parts(self, parts: list[np.ndarray]) -> list[np.ndarray]:
        """Evaluate a one-input function on 1-D `parts` laid end to end; the outputs' own buffers (not copies).

        ValueError when the parts do not add up to the input's size.
        """
        if self._input is None:
            raise ValueError(f"{self.function.name()}: evaluate_parts needs a one-input function, this one has "
                             f"{len(self._sizes)}")
        np.concatenate(parts, out=self.head)
        self._evaluate()
        return self.outputs


def rows_matrix(flat: SX, rows: int, cols: int) -> SX:
    """A rows x cols matrix from its entries row by row (numpy's order)."""
    return ca.reshape(flat, cols, rows).T


def pose_sx(flat: SX) -> SX:
    """4x4 pose from its 16 entries row by row."""
    return rows_matrix(flat, 4, 4)


def rotation_sx(flat: SX) -> SX:
    """3x3 rotation from its 9 entries row by row."""
    return rows_matrix(flat, 3, 3)


def rows_flat(matrix: SX) -> SX:
    """The entries of a matrix row by row (the inverse of rows_matrix, pose_sx and rotation_sx)."""
    return ca.reshape(matrix.T, -1, 1)


def cross(a: SX, b: SX) -> SX:
    return ca.vertcat(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def skew(v: SX) -> SX:
    return ca.vertcat(ca.horzcat(0, -v[2], v[1]), ca.horzcat(v[2], 0, -v[0]), ca.horzcat(-v[1], v[0], 0))


def so3_log(r: SX) -> SX:
    """Rotation vector [rad] of a rotation matrix, exact near 0 and near pi (as models.so3.log)."""
    cos = ca.fmin(1.0, ca.fmax(-1.0, 0.5 * (r[0, 0] + r[1, 1] + r[2, 2] - 1.0)))
    angle = ca.acos(cos)
    s = ca.vertcat(r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1])
    general = angle / (2.0 * ca.sin(angle)) * s
    # near pi: the axis from the column of the largest diagonal entry
    axes = [(r[:, c] + ca.DM(np.eye(3)[:, c])) / ca.sqrt(2.0 * (1.0 + r[c, c])) for c in range(3)]
    first = ca.logic_and(r[0, 0] >= r[1, 1], r[0, 0] >= r[2, 2])
    second = r[1, 1] >= r[2, 2]
    near_pi = angle * ca.if_else(first, axes[0], ca.if_else(second, axes[1], axes[2]))
    return ca.if_else(angle < 1e-9, 0.5 * s, ca.if_else(np.pi - angle < 1e-6, near_pi, general))


def so3_exp(v: SX) -> SX:
    """Rotation matrix of a rotation vector [rad] (Rodrigues, as models.so3.exp)."""
    angle2 = ca.dot(v, v)
    small = angle2 < 1e-18
    angle = ca.sqrt(angle2)
    a = ca.if_else(small, 1.0, ca.sin(angle) / angle)
    b = ca.if_else(small, 0.5, (1.0 - ca.cos(angle)) / angle2)
    k = skew(v)
    return ca.SX.eye(3) + a * k + b * (k @ k)


def inverse_pose(pose: SX) -> SX:
    """Inverse of a rigid 4x4 transform."""
    rt = pose[:3, :3].T
    return ca.vertcat(ca.horzcat(rt, -rt @ pose[:3, 3]), ca.DM([[0.0, 0.0, 0.0, 1.0]]))


def make_pose(rotation: SX, position: SX) -> SX:
    return ca.vertcat(ca.horzcat(rotation, position), ca.DM([[0.0, 0.0, 0.0, 1.0]]))


def quaternion_sx(r: SX) -> SX:
    """Unit quaternion [w, x, y, z], w >= 0, of a rotation matrix (as models.so3.quaternion_from_matrix: Shepperd,
    the largest diagonal term first, the same operations in the same order; the same values, though a -0.0
    comes out as 0.0: if_else adds the selected branch to a zero)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (r[i, j] for i in range(3) for j in range(3))
    trace = r00 + r11 + r22
    s0 = 2.0 * ca.sqrt(1.0 + trace)
    s1 = 2.0 * ca.sqrt(1.0 + r00 - r11 - r22)
    s2 = 2.0 * ca.sqrt(1.0 + r11 - r00 - r22)
    s3 = 2.0 * ca.sqrt(1.0 + r22 - r00 - r11)
    branches = [ca.vertcat(0.25 * s0, (r21 - r12) / s0, (r02 - r20) / s0, (r10 - r01) / s0),
                ca.vertcat((r21 - r12) / s1, 0.25 * s1, (r01 + r10) / s1, (r02 + r20) / s1),
                ca.vertcat((r02 - r20) / s2, (r01 + r10) / s2, 0.25 * s2, (r12 + r21) / s2),
                ca.vertcat((r10 - r01) / s3, (r02 + r20) / s3, (r12 + r21) / s3, 0.25 * s3)]
    # the branches not taken may hold NaN (a root of a negative number): if_else selects, it does not mix
    q = ca.if_else(trace > 0.0, branches[0], ca.if_else(ca.logic_and(r00 > r11, r00 > r22), branches[1],
                                                        ca.if_else(r11 > r22, branches[2], branches[3])))
    scale = ca.if_else(q[0] < 0.0, -1.0, 1.0) / ca.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return scale * q


def rotation_from_quaternion_sx(quaternion: SX) -> SX:
    """Rotation matrix of a quaternion [w, x, y, z], normalised first (as models.so3.matrix_from_quaternion, to
    4.4e-16: CasADi folds w * (1 / n) into w / n)."""
    w, x, y, z = (quaternion[i] for i in range(4))
    n = 1.0 / ca.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w * n, x * n, y * n, z * n
    return ca.vertcat(
        ca.horzcat(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
        ca.horzcat(2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
        ca.horzcat(2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)),
    )
