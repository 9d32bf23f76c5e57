"""The loop's default backend gives the same answer to the same calls, bit for bit: replayed twice in one
process, and in a fresh process (where memory lies otherwise)."""

import hashlib
import os
import subprocess
import sys
from pathlib import Path

from solvers.backends import make_backend
from solvers.distribution import solve_distribution
from solvers.priority import Priority
from tests.solvers.test_strict_priority import PROBLEMS

ROOT = Path(__file__).resolve().parents[2]


def answers_digest(backend: str = "daqp") -> str:
    """SHA-256 of every answer's bytes, the problems solved in sequence by one backend (warm starts carried)."""
    solver, digest = make_backend(backend), hashlib.sha256()
    for priority in (Priority.HIC_FIRST, Priority.INTERNAL_FIRST, Priority.WEIGHTED):
        for _, make in PROBLEMS:
            digest.update(solve_distribution(make(priority), solver, allow_fast_path=False).x.tobytes())
    return digest.hexdigest()


def test_replayed_calls_give_the_same_answers_bit_for_bit():
    assert answers_digest() == answers_digest()


def test_a_fresh_process_gives_the_same_answers_bit_for_bit():
    code = "from tests.solvers.test_repeatable import answers_digest; print(answers_digest())"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == answers_digest()
