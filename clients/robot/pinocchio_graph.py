"""An arm's Pinocchio terms as a CasADi graph: Pinocchio's own algorithms run on CasADi's SX symbols.

The pin wheel has no CasADi bindings, but Pinocchio is a header library templated on its scalar and it
ships the CasADi scalar's support (pinocchio/autodiff/casadi.hpp); CasADi's wheel ships its C++ headers,
Eigen and libcasadi. clients/robot/pinocchio_terms.cpp is built against them once per machine (a long build)
and, given an arm's model, writes the function terms(q, v) -> ArmModel's TERMS vector (the same Pinocchio
calls as ArmModel.update). The robot controller fuses it into its compiled state graph, so a cycle's
kinematics and dynamics cost no Python call. Where it cannot be built, `terms_function` returns None and
the controller calls Pinocchio from Python (same numbers to rounding).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin

from service.codegen.native_code import CACHE_DIR, cxx_compiler, cxx_program

SOURCE = Path(__file__).with_name("pinocchio_terms.cpp")
JOINT_TYPES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2, "JointModelRevoluteUnaligned": 3}
"""The joints the generator knows (its type codes): revolute about x, y, z, or an axis."""
GENERATE_TIMEOUT_S = 120.0


def _build_flags() -> tuple[list[str], list[str]] | None:
    """Compiler flags and libraries for the generator, from the installed wheels; None if a part is missing."""
    casadi_dir = Path(ca.__file__).parent
    pinocchio_include = next((p / "include" for p in Path(pin.__file__).parents
                              if (p / "include" / "pinocchio").is_dir()), None)
    eigen = casadi_dir / "include" / "eigen3"
    if pinocchio_include is None or not (eigen / "Eigen").is_dir() or not (casadi_dir / "include" / "casadi").is_dir():
        return None
    # the definitions Pinocchio's CMake package exports: boost's variant of more than 20 joint types
    definitions = ["-DBOOST_MPL_LIMIT_LIST_SIZE=30", "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30",
                   "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS", "-DBOOST_FUSION_INVOKE_MAX_ARITY=12"]
    # the versions, though unused by the source, key the cached program to the wheels it was built against
    versions = [f"-DTANDEM_CASADI_VERSION={ca.__version__}", f"-DTANDEM_PINOCCHIO_VERSION={pin.__version__}"]
    flags = ["-O0", "-std=c++17", *definitions, *versions, f"-I{pinocchio_include}", f"-I{casadi_dir / 'include'}",
             f"-I{eigen}"]
    return flags, [f"-L{casadi_dir}", "-lcasadi", f"-Wl,-rpath,{casadi_dir}"]


_reported = False  # that the generator did not build, once per process


def generator() -> Path | None:
    """The built generator program (built now if it is not in the cache), or None."""
    flags = _build_flags()
    if flags is None:
        return None
    built = cxx_program("pinocchio_terms", SOURCE.read_text(), *flags,
                        announce="tandem: building the generator of the arms' Pinocchio graphs (about 35 s, once)")
    global _reported
    if built is None and not _reported and cxx_compiler() is not None:
        _reported = True
        print("tandem: the Pinocchio graph generator did not build (the compiler's message is in "
              f"{CACHE_DIR}/pinocchio_terms-*.failed): the robot controllers call Pinocchio from Python",
              file=sys.stderr)
    return built


def arm_description(model: pin.Model, frame: int) -> str | None:
    """`model` and its frame `frame` as the generator reads them; None for a joint it does not know."""
    numbers: list[float] = [*model.gravity.linear, model.njoints - 1]
    for k in range(1, model.njoints):
        joint = model.joints[k]
        if joint.shortname() not in JOINT_TYPES or joint.nq != 1 or joint.nv != 1:
            return None
        axis = joint.extract().axis if joint.shortname() == "JointModelRevoluteUnaligned" else np.zeros(3)
        placement, inertia = model.jointPlacements[k], model.inertias[k]
        numbers += [model.parents[k], JOINT_TYPES[joint.shortname()], *axis, *placement.rotation.ravel(),
                    *placement.translation, inertia.mass, *inertia.lever, *inertia.inertia.ravel()]
    numbers += [*model.armature]
    grasp = model.frames[frame]
    numbers += [grasp.parentJoint, *grasp.placement.rotation.ravel(), *grasp.placement.translation]
    return " ".join(repr(float(x)) for x in numbers) + "\n"


def terms_function(model: pin.Model, frame: int) -> ca.Function | None:
    """terms(q [rad], v [rad/s]) -> ArmModel's TERMS vector as a CasADi SX function, or None where the generator
    cannot be built or does not know the model's joints. Generated once per model (cached by its description)."""
    description = arm_description(model, frame)
    program = generator() if description is not None else None
    if program is None:
        return None
    digest = hashlib.sha256(program.name.encode() + description.encode()).hexdigest()[:16]
    cached = CACHE_DIR / f"pinocchio_terms-{digest}.casadi"
    text = cached.read_text() if cached.exists() else None
    if text is None:
        try:
            done = subprocess.run([str(program)], input=description, capture_output=True, text=True,
                                  timeout=GENERATE_TIMEOUT_S)
        except (OSError, subprocess.TimeoutExpired):
            return None
        if done.returncode != 0:
            return None
        text = done.stdout.strip()
        try:
            with tempfile.NamedTemporaryFile("w", dir=CACHE_DIR, delete=False, prefix=".pinocchio_terms-") as f:
                f.write(text)
            os.chmod(f.name, 0o644)
            os.replace(f.name, cached)
        except OSError:
            pass  # not cached: generated again next time
    try:
        return ca.Function.deserialize(text)
    except RuntimeError:  # a cached file CasADi cannot read: Pinocchio from Python instead
        return None
