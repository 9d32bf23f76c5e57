"""The plant's step in C (clients/plant/plant_step.c): torques, physics substeps and sensors in one call.

MuJoCo's own step is a small share of the plant's 1 ms period; the Python around it (the torque check,
the two binding calls, the sensor model's numpy operations) cost about as much again, most of it on cold
caches in a running cell. The C step takes MuJoCo's model and data by address and calls the library
the bindings loaded. Built once per machine like the service's graphs (service/codegen/native_code.py); where
it cannot be built, the plant steps in Python with the same numbers.
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import mujoco
import numpy as np

from service.codegen.native_code import address, shared_library

SOURCE = Path(__file__).with_name("plant_step.c")


class _PlantStep(ctypes.Structure):
    _fields_ = [
        ("model", ctypes.c_void_p), ("data", ctypes.c_void_p), ("torques", ctypes.c_void_p),
        ("n_torques", ctypes.c_int), ("substeps", ctypes.c_int), ("noise", ctypes.c_void_p),
        ("signed_inv_step", ctypes.c_void_p), ("step", ctypes.c_void_p), ("sign", ctypes.c_void_p),
        ("n_raw", ctypes.c_int), ("reading", ctypes.c_void_p), ("truth_of", ctypes.c_void_p),
        ("n_truth", ctypes.c_int), ("truth", ctypes.c_void_p),
    ]


@functools.lru_cache(maxsize=1)
def _function():
    """tandem_plant_step from the compiled library, or None (no compiler, TANDEM_NATIVE=0, no MuJoCo library).

    Decided once per process (TANDEM_NATIVE is read at the first plant's construction).
    """
    package = Path(mujoco.__file__).parent
    libraries = sorted(package.glob("libmujoco.so*"))
    if not libraries or not (package / "include" / "mujoco" / "mujoco.h").exists():
        return None
    path = shared_library("plant_step", SOURCE.read_text(),
                          [f"-I{package / 'include'}", str(libraries[-1]), f"-Wl,-rpath,{package}"])
    if path is None:
        return None
    try:
        function = ctypes.CDLL(str(path)).tandem_plant_step
    except OSError:  # built but not loadable here (a cache on a noexec mount, say)
        return None
    function.argtypes = [ctypes.POINTER(_PlantStep), ctypes.c_int]
    function.restype = ctypes.c_int
    return function



class NativeStep:
    """One control period in C for a plant without a wall (the wall's force is Python, applied every substep).

    torques: the input buffer (n_arms, dof) the caller fills; step(noise_row) -> False when a torque is not
    finite (nothing applied); reading: the sensors' raw blocks (n_arms, 2*dof + 6) after a step; truth: the
    numbers of `truth_views` (views into `data`, laid end to end) after a step, gathered in C where the
    plant concatenated them.
    """

    def __init__(self, function, model: mujoco.MjModel, data: mujoco.MjData, n_arms: int, dof: int, substeps: int,
                 noise: np.ndarray, signed_inv_step: np.ndarray, step: np.ndarray, sign: np.ndarray,
                 truth_views: tuple[np.ndarray, ...] = ()):
        width = 2 * dof + 6
        self._function = function
        self.torques = np.zeros((n_arms, dof))
        self.reading = np.zeros((n_arms, width))
        # per-channel constants tiled over the arms: the C loop runs over one flat block
        self._constants = [np.ascontiguousarray(np.tile(c, n_arms), dtype=float) for c in (signed_inv_step, step, sign)]
        self._noise = noise  # kept alive: the struct holds its address
        self._keep = (model, data)
        sis, stp, sgn = (address(c) for c in self._constants)
        # each number's address (a view may be strided); the views kept alive with them
        self._truth_views = truth_views
        self._truth_of = np.array([address(v) + i * v.strides[0] for v in truth_views for i in range(len(v))],
                                  dtype=np.uintp)
        self.truth = np.zeros(len(self._truth_of))
        self._struct = _PlantStep(model._address, data._address, address(self.torques), n_arms * dof, substeps,
                                  address(noise), sis, stp, sgn, n_arms * width, address(self.reading),
                                  address(self._truth_of), len(self._truth_of), address(self.truth))
        self._pointer = ctypes.byref(self._struct)

    @classmethod
    def build(cls, *args, **kwargs) -> NativeStep | None:
        """A NativeStep, or None where the C step cannot be built."""
        function = _function()
        return None if function is None else cls(function, *args, **kwargs)

    def step(self, noise_row: int) -> bool:
        """Apply `torques`, step, read; noise_row -1 for exact readings.

        False (and nothing done) on a non-finite torque."""
        return self._function(self._pointer, noise_row) == 0
