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


def test_native_code_gives_casadis_numbers_and_can_be_turned_off(monkeypatch):
    import shutil

    from service.symbolic import native

    v = ca.SX.sym("v", 3)
    function = ca.Function("so3_roundtrip", [v], [so3_log(so3_exp(v)), rows_flat(so3_exp(v))])
    if shutil.which("cc") is None:
        pytest.skip("no C compiler here: native() returns the function itself")
    compiled = native(function)
    assert compiled is not function
    rng = np.random.default_rng(5)
    for x in [np.zeros(3), *(rng.normal(size=3) * s for s in (1e-7, 1.0, 3.0))]:
        for a, b in zip(Compiled(function)(x), Compiled(compiled)(x)):
            np.testing.assert_array_equal(a, b)  # bit for bit: no fused multiply-adds
    monkeypatch.setenv("TANDEM_NATIVE", "0")
    assert native(function) is function
