"""The symbolic SO(3) maps against models.so3, and the compiled evaluation's interface."""

import casadi as ca
import numpy as np
import pytest

from models.so3 import exp, log
from service.symbolic import Compiled, rotation_sx, rows_flat, so3_exp, so3_log

_r = ca.SX.sym("r", 9)
_v = ca.SX.sym("v", 3)
LOG = Compiled(ca.Function("log", [_r], [so3_log(rotation_sx(_r))]))
EXP = Compiled(ca.Function("exp", [_v], [rows_flat(so3_exp(_v))]))


def _rotation_vectors(rng):
    out = [np.zeros(3), np.array([1e-12, 0.0, 0.0]), np.array([0.0, 0.0, np.pi]), np.array([0.0, np.pi - 1e-8, 0.0])]
    for scale in (1e-6, 0.1, 1.0, 3.0):
        for _ in range(10):
            out.append(rng.normal(size=3) * scale)
    for _ in range(10):  # within 1e-7 of pi, about a random axis
        axis = rng.normal(size=3)
        out.append(axis / np.linalg.norm(axis) * (np.pi - 1e-7 * rng.uniform()))
    return out


def test_symbolic_log_and_exp_equal_the_numeric_ones():
    rng = np.random.default_rng(3)
    for v in _rotation_vectors(rng):
        r = exp(v)
        np.testing.assert_allclose(EXP(v)[0].reshape(3, 3), r, atol=1e-14)
        np.testing.assert_allclose(LOG(r.ravel())[0], log(r), atol=1e-9)
        assert np.all(np.isfinite(LOG(r.ravel())[0]))  # the branches not taken leave no NaN behind


def test_compiled_checks_its_inputs():
    with pytest.raises(ValueError, match="inputs"):
        LOG(np.eye(3).ravel(), np.zeros(3))
    with pytest.raises(ValueError, match="9"):
        LOG(np.zeros(4))
