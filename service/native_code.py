"""Shared libraries built from C sources with the system's compiler, cached by the source's hash.

Used for the service's generated CasADi graphs (service/symbolic.py) and the plant's step
(clients/plant/plant_step.c). No compiler, `TANDEM_NATIVE=0`, or a source that does not build:
`shared_library` returns None and the caller keeps its Python or CasADi path (same numbers).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "tandem" / "native"
"""Where compiled libraries are kept, one per distinct source and flags."""

CC_FLAGS = ["-O1", "-fPIC", "-shared", "-ffp-contract=off"]
"""No contraction into fused multiply-adds: the machine code gives the same numbers as the numpy or CasADi path."""


def native_enabled() -> bool:
    """A C compiler is on the PATH and TANDEM_NATIVE is not 0."""
    return os.environ.get("TANDEM_NATIVE", "1") != "0" and shutil.which(os.environ.get("CC", "cc")) is not None


def shared_library(name: str, source: str, flags: Sequence[str] = ()) -> Path | None:
    """The library built from C `source` with CC_FLAGS + `flags` (compiled once, about 0.5 s), or None."""
    if not native_enabled():
        return None
    digest = hashlib.sha256(source.encode() + " ".join([*CC_FLAGS, *flags]).encode()).hexdigest()[:16]
    library = CACHE_DIR / f"{name}-{digest}.so"
    if library.exists():
        return library
    try:
        CACHE_DIR.mkdir(parents=True, exist_ok=True)
        # built beside its final place (one filesystem), then renamed: a concurrent process never sees half a file
        with tempfile.TemporaryDirectory(prefix=f".{name}-", dir=CACHE_DIR) as tmp:
            path = Path(tmp) / f"{name}.c"
            path.write_text(source)
            partial = Path(tmp) / library.name
            compiler = shutil.which(os.environ.get("CC", "cc"))
            done = subprocess.run([compiler, *CC_FLAGS, str(path), "-o", str(partial), *flags],
                                  capture_output=True, text=True)
            if done.returncode != 0:
                return None
            os.replace(partial, library)
    except OSError:  # a cache that cannot be written: the caller's own path instead
        return None
    return library
