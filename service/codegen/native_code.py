"""Shared libraries and programs built with the system's compilers, cached by the source's hash.

Used for the service's generated CasADi graphs (service/codegen/symbolic.py), the plant's step
(clients/plant/plant_step.c) and the generator of the arms' Pinocchio graphs
(clients/robot/pinocchio_terms.cpp). No compiler, `TANDEM_NATIVE=0`, or a source that does not
build: the builders return None and the caller keeps its Python or CasADi path (same numbers).
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "tandem" / "native"
"""Where compiled libraries are kept, one per distinct source and flags."""

CC_FLAGS = ["-O1", "-fPIC", "-shared", "-ffp-contract=off"]
"""No contraction into fused multiply-adds: the machine code gives the same numbers as the numpy or CasADi path."""


def _compiler(variable: str, default: str) -> str | None:
    """The compiler named by `variable` (else `default`) on the PATH, or None (also when TANDEM_NATIVE is 0)."""
    if os.environ.get("TANDEM_NATIVE", "1") == "0":
        return None
    return shutil.which(os.environ.get(variable, default))


def native_enabled() -> bool:
    """A C compiler is on the PATH and TANDEM_NATIVE is not 0."""
    return _compiler("CC", "cc") is not None


def cxx_compiler() -> str | None:
    """The C++ compiler (CXX, else c++) on the PATH, or None (also when TANDEM_NATIVE is 0)."""
    return _compiler("CXX", "c++")


def shared_library(name: str, source: str, flags: Sequence[str] = ()) -> Path | None:
    """The library built from C `source` with CC_FLAGS + `flags` (compiled once, then cached), or None."""
    compiler = _compiler("CC", "cc")
    if compiler is None:
        return None
    return _cached_build(f"{name}.so", source, ".c", [compiler, *CC_FLAGS], list(flags))


def cxx_program(name: str, source: str, flags: Sequence[str] = (), libraries: Sequence[str] = (),
                announce: str | None = None) -> Path | None:
    """The program built from C++ `source` with `flags` and linked with `libraries` (once per machine), or None
    when there is no C++ compiler, TANDEM_NATIVE is 0, or the source does not build. `announce` goes to stderr
    when the build starts (for a long one)."""
    compiler = cxx_compiler()
    if compiler is None:
        return None
    return _cached_build(name, source, ".cpp", [compiler, *flags], list(libraries), announce)


def address(array: np.ndarray) -> int:
    """Where a numpy array's first number lies in memory, for a C struct that holds it (keep the array alive)."""
    return array.__array_interface__["data"][0]


BUILD_TIMEOUT_S = 600.0
"""A build that takes longer is given up (and recorded as failed, like one that does not compile)."""


def _cached_build(name: str, source: str, source_suffix: str, before: list[str], after: list[str],
                  announce: str | None = None) -> Path | None:
    """`before` source -o target `after`, into the cache under `name` with the hash of all of it.

    A build that fails leaves `<target>.failed` with the compiler's message: later calls return None at
    once instead of compiling again (remove the file, or the cache, to try again).
    """
    digest = hashlib.sha256(source.encode() + " ".join([*before[1:], *after]).encode()).hexdigest()[:16]
    stem, dot, suffix = name.partition(".")
    target = CACHE_DIR / f"{stem}-{digest}{dot}{suffix}"
    failed = target.with_name(target.name + ".failed")
    if target.exists():
        return target
    if failed.exists():
        return None
    lock_path = CACHE_DIR / f".{target.name}.lock"
    try:
        CACHE_DIR.mkdir(parents=True, exist_ok=True)
        # one build at a time per target (processes started together wait for the first one's result); built
        # beside its final place (one filesystem), then renamed: nobody ever sees half a file
        with open(lock_path, "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                if target.exists() or failed.exists():
                    return target if target.exists() else None
                if announce:
                    print(announce, file=sys.stderr, flush=True)
                with tempfile.TemporaryDirectory(prefix=f".{stem}-", dir=CACHE_DIR) as tmp:
                    path = Path(tmp) / f"{stem}{source_suffix}"
                    path.write_text(source)
                    partial = Path(tmp) / target.name
                    try:
                        done = subprocess.run([*before, str(path), "-o", str(partial), *after], capture_output=True,
                                              text=True, timeout=BUILD_TIMEOUT_S)
                        message = done.stderr if done.returncode != 0 else None
                    except subprocess.TimeoutExpired:
                        message = f"gave up after {BUILD_TIMEOUT_S:g} s"
                    if message is not None:
                        failed.write_text(f"{' '.join(before)} {path.name} {' '.join(after)}\n{message}")
                        return None
                    os.replace(partial, target)
            finally:
                # every process that held the lock removes it: whoever still waits on it finds the outcome
                lock_path.unlink(missing_ok=True)
    except OSError:  # a cache that cannot be written: the caller's own path instead
        return None
    return target
