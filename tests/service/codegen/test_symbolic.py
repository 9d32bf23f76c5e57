"""The symbolic SO(3) maps against models.so3, and the compiled evaluation's interface."""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from models.so3 import exp, log
from service.codegen.symbolic import Compiled, rotation_sx, rows_flat, so3_exp, so3_log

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


def test_symbolic_log_and_exp_equal_the_numeric_ones(rng):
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

    from service.codegen.symbolic import native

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


def test_a_tail_stays_bound_and_evaluate_parts_fills_the_rest():
    x = ca.SX.sym("x", 5)
    compiled = Compiled(ca.Function("weighted", [x], [x[0] * x[3] + x[1] * x[4] + x[2]]), tail=np.array([2.0, 3.0]))
    assert compiled.evaluate_parts([np.array([1.0, 1.0, 0.5])])[0][0] == 5.5
    assert compiled.evaluate_parts([np.array([2.0, 0.0, 0.0])])[0][0] == 4.0  # the tail is still there
    with pytest.raises(ValueError, match="tail"):
        Compiled(ca.Function("weighted", [x], [x[0]]), tail=np.zeros(6))


def _build_in(monkeypatch, tmp_path, source: str):
    import service.codegen.native_code as native_code

    monkeypatch.setattr(native_code, "CACHE_DIR", tmp_path)
    return native_code.shared_library("probe", source)


needs_cc = pytest.mark.skipif(__import__("shutil").which("cc") is None, reason="no C compiler here")


@needs_cc
def test_a_library_is_built_once_into_the_cache_and_leaves_no_lock(monkeypatch, tmp_path):
    source = "double probe(double x) { return 2.0 * x; }\n"
    first = _build_in(monkeypatch, tmp_path, source)
    assert first is not None and first.parent == tmp_path and first.name.startswith("probe-")
    built_at = first.stat().st_mtime_ns
    assert _build_in(monkeypatch, tmp_path, source) == first and first.stat().st_mtime_ns == built_at
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.name]  # no lock, no temporary folder left
    assert _build_in(monkeypatch, tmp_path, "this is not C\n") is None  # the caller keeps its own path
    [failed] = tmp_path.glob("*.failed")
    assert "error" in failed.read_text()  # the compiler's message, kept

    def no_compiling(*args, **kwargs):
        raise AssertionError("a build that failed once is not tried again")

    monkeypatch.setattr("service.codegen.native_code.subprocess.run", no_compiling)
    assert _build_in(monkeypatch, tmp_path, "this is not C\n") is None
    assert not list(tmp_path.glob(".*.lock"))


@needs_cc
def test_builders_started_together_all_get_the_one_library(tmp_path):
    import subprocess
    import sys

    script = ("import sys, service.codegen.native_code as n; from pathlib import Path; "
              "n.CACHE_DIR = Path(sys.argv[1]); "
              "print(n.shared_library('together', 'int together(void) { return 7; }\\n'))")
    runs = [subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.PIPE, text=True)
            for _ in range(3)]
    paths = {run.communicate(timeout=60)[0].strip() for run in runs}
    assert len(paths) == 1 and paths != {"None"}
    assert [p.name for p in tmp_path.iterdir()] == [Path(paths.pop()).name]
