"""Layouts of packed vectors (service/codegen/layout.py): where each part lies, cutting and joining on numpy
and CasADi, the refusals, and the real layouts against what their graphs compute part by part."""

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clients.robot.arm_model import TERMS, ArmModel
from clients.robot.controller import (
    COMMAND_IN,
    COMMAND_OUT,
    READINGS,
    READINGS_IN_FRAME,
    STATE_IN,
    STATE_OUT,
    STATE_OUT_TERMS,
    STATE_TERMS_IN,
    RobotController,
)
from clients.robot.native_frames import LAYOUT_DEFINES
from models.arms import ARMS
from models.cell import Cell, CellConfig
from models.so3 import exp, rotation_error
from service.codegen.layout import Layout
from service.cooperation.task import builtin_task
from service.coordination import cycle_graph, fast_distribution
from service.coordination.coordinator import CoordinationService
from service.coordination.decomposer import MOTION
from service.coordination.force_estimation import (
    EQ5_STATE,
    EQ6_STATE,
    FILTER_STATE,
    OBSERVER_STATE,
    make_estimator,
)
from service.coordination.hic import REFERENCE
from service.coordination.synthesizers import synthesize_forces, synthesize_motion
from service.wire.messages import (
    ARM_SETPOINT,
    ARM_SETPOINT_WIRE,
    ARM_STATE,
    ARM_STATE_WIRE,
    POSE_WIRE,
    SETPOINT_WIRE_WRENCH,
    ArmSetpoint,
    ArmState,
)
from service.wire.protocol import FIELDS, LAYOUTS, Kind, field_slice

PERIOD = 0.001
SOME = Layout((("pose", 16), ("twist", 6), ("flag", 1), ("empty", 0), ("inner", Layout((("a", 2), ("b", 3))))),
              "some vector")

REAL = {
    "ARM_STATE": ARM_STATE, "ARM_SETPOINT": ARM_SETPOINT, "ARM_STATE_WIRE": ARM_STATE_WIRE,
    "ARM_SETPOINT_WIRE": ARM_SETPOINT_WIRE, "POSE_WIRE": POSE_WIRE, "REFERENCE": REFERENCE, "MOTION": MOTION,
    "TERMS": TERMS, "READINGS": READINGS, "STATE_IN": STATE_IN, "STATE_TERMS_IN": STATE_TERMS_IN,
    "STATE_OUT": STATE_OUT, "STATE_OUT_TERMS": STATE_OUT_TERMS, "COMMAND_IN": COMMAND_IN, "COMMAND_OUT": COMMAND_OUT,
    "LOGGED": cycle_graph.LOGGED, "logged(2)": cycle_graph.logged_layout(2),
    "SCALAR_INPUTS": cycle_graph.SCALAR_INPUTS, "SCALAR_OUTPUTS": cycle_graph.SCALAR_OUTPUTS,
    "cycle input(3)": cycle_graph.input_layout(3, 20), "cycle output(3)": cycle_graph.output_layout(3, 20),
    "fast input(3)": fast_distribution.input_layout(3), "fast output(3)": fast_distribution.output_layout(3),
    "EQ5_STATE": EQ5_STATE, "EQ6_STATE": EQ6_STATE, "FILTER_STATE": FILTER_STATE, "OBSERVER_STATE": OBSERVER_STATE,
    **{f"{kind.name} body": layout for kind, layout in LAYOUTS.items()},
}


def _assert_contiguous(layout: Layout) -> None:
    """Every part begins where the one before ends and the last ends at the total; a nested part's own parts
    likewise inside it, and its dotted paths where they lie in the whole."""
    at = 0
    for name, size in layout:
        assert layout.slice(name) == slice(at, at + size), name
        inner = layout.part(name)
        if inner is not None:
            assert inner.size == size
            _assert_contiguous(inner)
            for sub in inner.names:
                cut = inner.slice(sub)
                assert layout.slice(f"{name}.{sub}") == slice(at + cut.start, at + cut.stop), f"{name}.{sub}"
        at += size
    assert at == layout.size == sum(layout.sizes.values())


@pytest.mark.parametrize("name", list(REAL))
def test_the_real_layouts_parts_are_contiguous_and_cover_the_total(name):
    _assert_contiguous(REAL[name])


@given(sizes=st.lists(st.integers(0, 40), max_size=12))
@settings(max_examples=50, deadline=None)
def test_any_layouts_parts_are_contiguous_cover_the_total_and_cut_back_to_the_vector(sizes):
    layout = Layout((f"p{k}", n) for k, n in enumerate(sizes))
    _assert_contiguous(layout)
    flat = np.arange(float(layout.size))
    views = layout.views(flat)
    np.testing.assert_array_equal(layout.concatenate(**views), flat)
    np.testing.assert_array_equal(layout.concatenate(*layout.cut(flat)), flat)


def test_nested_parts_and_dotted_paths():
    assert SOME.size == 16 + 6 + 1 + 0 + 5
    assert SOME["inner"] == slice(23, 28) and SOME["inner.b"] == slice(25, 28) and SOME.offset("inner.a") == 23
    assert SOME.size_of("inner.b") == 3 and "inner.b" in SOME and "inner.c" not in SOME and "flag.x" not in SOME
    assert SOME.part("inner") == Layout((("a", 2), ("b", 3))) and SOME.part("pose") is None
    joined = SOME + Layout((("tail", 2),))
    assert joined.names[-1] == "tail" and joined["inner.b"] == SOME["inner.b"] and joined.size == SOME.size + 2
    repeated = Layout.repeat("x", 6, 3)
    assert repeated.names == ("x[0]", "x[1]", "x[2]") and repeated["x[2]"] == slice(12, 18)
    with pytest.raises(KeyError, match="some vector has no part 'nothing'"):
        SOME.slice("nothing")
    with pytest.raises(ValueError, match="part 'pose' is given twice"):
        Layout((("pose", 16), ("pose", 7)))


def test_numpy_views_are_views_and_join_back():
    flat = np.random.default_rng(1).normal(size=SOME.size)
    views = SOME.views(flat)
    assert all(np.shares_memory(v, flat) for v in views.values() if v.size)
    assert [v.tolist() for v in SOME.cut(flat)] == [v.tolist() for v in views.values()]
    views["twist"][:] = 7.0
    np.testing.assert_array_equal(flat[16:22], 7.0)
    np.testing.assert_array_equal(SOME.concatenate(**views), flat)
    np.testing.assert_array_equal(SOME.concatenate(*views.values()), flat)
    # a 4x4 pose part joins row by row, numpy's order and the graphs'
    pose = flat[:16].reshape(4, 4)
    np.testing.assert_array_equal(SOME.concatenate(**{**views, "pose": pose}), flat)


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_casadi_symbols_cut_and_join_back(kind):
    symbol, parts = SOME.sym("v", kind)
    assert [parts[name].shape for name in SOME.names] == [(n, 1) if n else (0, 1) for _, n in SOME]
    joined = ca.Function("joined", [symbol], [SOME.vertcat(**parts)])
    reordered = ca.Function("parts", [symbol], [parts["inner"], parts["pose"]])
    flat = np.random.default_rng(2).normal(size=SOME.size)
    np.testing.assert_array_equal(np.ravel(joined(flat)), flat)
    inner, pose = (np.ravel(v) for v in reordered(flat))
    np.testing.assert_array_equal(inner, flat[SOME["inner"]])
    np.testing.assert_array_equal(pose, flat[SOME["pose"]])
    assert SOME.vertcat(*SOME.cut(symbol)).shape == (SOME.size, 1)


def test_a_wrong_sized_part_is_refused_by_its_name():
    flat = np.zeros(SOME.size)
    views = SOME.views(flat)
    bad = {**views, "twist": np.zeros(5)}
    with pytest.raises(ValueError, match=r"some vector: part 'twist' has 5 numbers \(shape \(5,\)\), expected 6"):
        SOME.concatenate(**bad)
    symbol, parts = SOME.sym()
    with pytest.raises(ValueError, match=r"some vector: part 'flag' has 2 numbers .*expected 1"):
        SOME.vertcat(**{**parts, "flag": ca.SX.sym("f", 2)})
    with pytest.raises(ValueError, match="part 'pose' must be a column"):
        SOME.vertcat(**{**parts, "pose": ca.SX.sym("p", 4, 4)})
    with pytest.raises(ValueError, match="missing 'inner'"):
        SOME.concatenate(**{k: v for k, v in views.items() if k != "inner"})
    with pytest.raises(ValueError, match="no part named 'extra'"):
        SOME.concatenate(**views, extra=np.zeros(1))
    with pytest.raises(ValueError, match="expected 5 parts"):
        SOME.concatenate(flat)
    with pytest.raises(ValueError, match="expected a vector of 28 numbers, got shape"):
        SOME.split(ca.SX.sym("short", 27))
    with pytest.raises(ValueError, match="expected 28 numbers in one dimension"):
        SOME.views(np.zeros((28, 1)))
    with pytest.raises(TypeError, match="in order or by name"):
        SOME.concatenate(flat, pose=flat)


def test_the_packer_lists_one_number_parts_by_keyword_in_order():
    pack = cycle_graph.scalar_inputs
    values = {name: float(k) for k, name in enumerate(reversed(cycle_graph.SCALAR_INPUTS.names))}
    assert pack(**values) == [values[name] for name in cycle_graph.SCALAR_INPUTS.names]
    with pytest.raises(TypeError):
        pack(*values.values())
    with pytest.raises(ValueError, match="one number a part"):
        SOME.packer()


def test_c_defines_are_the_layouts_offsets():
    defines = SOME.defines("V")
    assert defines["V_N"] == SOME.size and defines["V_INNER_B_AT"] == 25 and defines["V_INNER_B_N"] == 3
    assert defines["V_TWIST_AT"] == 16 and defines["V_FLAG_N"] == 1
    assert LAYOUT_DEFINES["STATE_OUT_STATE_TWIST_AT"] == STATE_OUT_TERMS.offset("state.twist")
    assert LAYOUT_DEFINES["COMMAND_OUT_SATURATED_AT"] == COMMAND_OUT.offset("saturated")
    with pytest.raises(ValueError, match="cannot be part of a C name"):
        Layout.repeat("x", 6, 2).defines("X")


def test_the_protocols_fields_are_its_layouts_and_the_readings_a_frames_first_fields():
    for kind, fields in FIELDS.items():
        assert list(LAYOUTS[kind]) == list(fields)
        for name, _ in fields:
            assert field_slice(kind, name) == LAYOUTS[kind][name]
    frame = LAYOUTS[Kind.SENSOR_FRAME]
    for name in READINGS.names:
        cut = frame[name]
        assert slice(cut.start - READINGS_IN_FRAME.start, cut.stop - READINGS_IN_FRAME.start) == READINGS[name]
    assert READINGS_IN_FRAME.stop - READINGS_IN_FRAME.start == READINGS.size
    assert SETPOINT_WIRE_WRENCH == ARM_SETPOINT_WIRE["wrench"]


def _controller(ki: float, pinocchio_in_graph: bool = True) -> RobotController:
    return RobotController(0, ArmModel(ARMS["sv3x"], np.eye(4)), PERIOD, kp=1600.0, kv=80.0, ki=ki,
                           velocity_cutoff=35.0, pinocchio_in_graph=pinocchio_in_graph)


@pytest.mark.parametrize("wrench_scale", [1.0, 3000.0])
def test_the_command_graphs_output_is_command_out_part_by_part(wrench_scale):
    """COMMAND_IN built by name, the command graph evaluated once, each COMMAND_OUT part against eqs. (14)-(15)
    on numpy: torques, motion torques, the new integral and the saturation flag would not all agree if one
    offset of either layout were off."""
    rng = np.random.default_rng(4)
    controller = _controller(ki=30.0)
    arm = controller.model
    arm.update(rng.uniform(-0.8, 0.8, 6), rng.normal(scale=0.1, size=6))
    pose = arm.pose.copy()
    pose[:3, :3] = exp(rng.normal(scale=1e-3, size=3)) @ pose[:3, :3]
    pose[:3, 3] += rng.normal(scale=1e-3, size=3)
    setpoint = ArmSetpoint(pose, rng.normal(scale=0.01, size=6), rng.normal(scale=0.1, size=6),
                           wrench_scale * rng.normal(size=6))
    twist, integral = rng.normal(scale=0.01, size=6), rng.normal(scale=1e-4, size=6)
    packed = COMMAND_IN.concatenate(setpoint=setpoint.wire_body(), terms=arm.terms, twist=twist, integral=integral)
    out = COMMAND_OUT.views(np.ravel(controller.command_function(packed)))

    error = np.r_[pose[:3, 3] - arm.pose[:3, 3], rotation_error(pose[:3, :3], arm.pose[:3, :3])]
    new_integral = np.clip(integral + PERIOD * error, -controller.integral_limit, controller.integral_limit)
    f_prime = (setpoint.acceleration + controller.kv * (setpoint.twist - twist) + controller.kp * error
               + controller.ki * new_integral)
    motion = arm.mass_matrix @ np.linalg.solve(arm.jacobian, f_prime - arm.jdot_dq) + arm.bias
    tau = motion + arm.jacobian.T @ setpoint.wrench
    torques = np.clip(tau, -arm.torque_limits, arm.torque_limits)
    np.testing.assert_allclose(out["integral"], new_integral, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(out["motion_torque"], motion, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(out["torques"], torques, rtol=1e-8, atol=1e-8)
    assert out["saturated"][0] == float(np.any(torques != tau)) == float(wrench_scale > 1.0)


@pytest.mark.parametrize("pinocchio_in_graph", [True, False])
def test_the_state_graphs_output_is_state_out_part_by_part(pinocchio_in_graph):
    """The state graph's input built by name (STATE_IN or STATE_TERMS_IN), its output cut by STATE_OUT(_TERMS),
    each part against the arm model on numpy: the state's own parts, its message body, the filtered velocities
    and Pinocchio's terms."""
    rng = np.random.default_rng(6)
    controller = _controller(ki=0.0, pinocchio_in_graph=pinocchio_in_graph)
    if pinocchio_in_graph and not controller.pinocchio_in_graph:
        pytest.skip("Pinocchio's graph does not build here")
    q, dq, previous = rng.uniform(-0.8, 0.8, 6), rng.normal(scale=0.1, size=6), rng.normal(scale=0.1, size=6)
    sensor, motion = rng.normal(size=6), rng.normal(size=6)
    filtered = previous + controller._velocity_gain * (dq - previous)
    arm = ArmModel(ARMS["sv3x"], np.eye(4))
    arm.update(q, filtered)
    if pinocchio_in_graph:
        packed = STATE_IN.concatenate(readings=READINGS.concatenate(q=q, dq=dq, wrench_sensor=sensor),
                                      previous_dq=previous, motion_torque=motion)
        flat = np.ravel(controller.state_function(packed))
        out = STATE_OUT_TERMS.views(flat)
        np.testing.assert_allclose(out["filtered_dq"], filtered, rtol=1e-15)
        np.testing.assert_allclose(out["terms"], arm.terms, rtol=1e-9, atol=1e-9)
    else:
        packed = STATE_TERMS_IN.concatenate(terms=arm.terms, dq=filtered, wrench_sensor=sensor, motion_torque=motion)
        flat = np.ravel(controller._state.function(packed))
        out = STATE_OUT.views(flat)
    state = ARM_STATE.views(out["state"])
    np.testing.assert_allclose(state["pose"], arm.pose.ravel(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(state["twist"], arm.jacobian @ filtered, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(state["wrench"], arm.grasp_wrench_from_sensor(sensor), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(state["torque_map"], arm.jacobian.ravel(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(state["torque_low"], -arm.torque_limits - motion, rtol=1e-15)
    np.testing.assert_allclose(state["torque_high"], arm.torque_limits - motion, rtol=1e-15)
    np.testing.assert_allclose(out["body"], ArmState.from_vector(out["state"].copy()).wire_body(), rtol=0, atol=1e-15)


def _wall_service() -> tuple[CoordinationService, list[ArmState]]:
    cell = Cell(CellConfig())
    service = CoordinationService(builtin_task("wall"), cell.box, [cell.box_T_grasp(k) for k in range(2)],
                                  [3.0, 6.0], PERIOD)
    rng = np.random.default_rng(9)
    states = []
    for k in range(2):
        pose = cell.world_T_box_nominal() @ cell.box_T_grasp(k)
        states.append(ArmState(pose, rng.normal(scale=0.01, size=6), rng.normal(size=6) + 3.0 * k, np.eye(6),
                               -1e3 * np.ones(6), 1e3 * np.ones(6)))
    return service, states


@pytest.mark.parametrize("stopped", [0.0, 1.0])
def test_the_cycle_graphs_logged_block_is_what_its_layout_names(stopped):
    """The fused cycle graph evaluated on inputs given by name (scalar_inputs), its outputs cut by the graph's
    layouts: the logged block's parts against the blocks' numpy twins and the inputs they come from, and each
    setpoint body's wrench against the fast path's x (the offsets inside the bodies)."""
    service, states = _wall_service()
    service.start(states, running=True)  # the plan: its origin and rotation are the states' object pose
    graph = service.graph
    assert (graph.inputs.size, graph.outputs.size) == (graph.compiled.function.nnz_in(0),
                                                       graph.compiled.function.nnz_out(0))
    hold = np.eye(4)
    hold[:3, :3], hold[:3, 3] = exp(np.array([0.1, -0.2, 0.3])), np.array([0.4, -0.5, 0.6])
    scalars = cycle_graph.scalar_inputs(
        path_time=0.25, rate=1.0, rate_dot=0.0, ramp=0.37, stopped=stopped, squeeze_desired=5.0, hold_integral=0.0,
        internal_kp=0.1, internal_ki=2.0, relative_damping=0.2, dt=PERIOD, sample_dt=PERIOD)
    out = graph.evaluate([s.wire_body() for s in states], scalars, hold, service.planner.origin,
                         service.planner.rotation, np.eye(4), np.zeros(6), np.zeros(service.estimator.state_size),
                         np.zeros(4))
    logged = graph.outputs.part("logged").views(out.logged)
    for name, cut in cycle_graph.LOGGED_SLICES.items():  # what the coordinator's record reads
        np.testing.assert_array_equal(out.logged[cut], logged[name])

    pose, twist = synthesize_motion([s.pose for s in states], service.box_T_grasps, [s.twist for s in states],
                                    service._grasp_T_boxes)
    object_wrench = synthesize_forces(np.array([s.pose[:3, 3] for s in states]), pose[:3, 3],
                                      np.array([s.wrench for s in states]))[0]
    np.testing.assert_array_equal(logged["grasp_measured"], np.concatenate([s.wrench for s in states]))
    np.testing.assert_allclose(logged["object_twist"], twist, atol=1e-12)
    np.testing.assert_allclose(logged["object_wrench"], object_wrench, atol=1e-10)
    np.testing.assert_allclose(logged["env_command"], 0.37 * np.asarray(service.task.env_force), atol=1e-15)
    assert np.any(logged["env_command"] != 0.0)
    ref_position = hold[:3, 3] if stopped else service.planner.reference(0.25).position
    ref_rotation = hold[:3, :3] if stopped else service.planner.rotation
    np.testing.assert_allclose(logged["ref_position"], ref_position, atol=1e-12)
    np.testing.assert_allclose(logged["ref_rotation"], np.ravel(ref_rotation), atol=1e-12)
    np.testing.assert_allclose(out.pose, pose.ravel(), atol=1e-12)

    bodies = out.setpoint_bodies.reshape(2, ARM_SETPOINT_WIRE.size)
    np.testing.assert_array_equal(bodies[:, SETPOINT_WIRE_WRENCH], out.x.reshape(2, 6))
    for body, motion in zip(bodies, out.setpoints.reshape(2, MOTION.size)):
        setpoint = ArmSetpoint.from_wire_body(body)
        parts = MOTION.views(motion)
        np.testing.assert_allclose(parts["pose"], setpoint.pose.ravel(), atol=1e-12)
        np.testing.assert_array_equal(parts["twist"], setpoint.twist)
        np.testing.assert_array_equal(parts["acceleration"], setpoint.acceleration)


def test_the_fast_paths_output_is_its_layout():
    """The fast distribution's raw output cut by output_layout is what FastDistribution returns."""
    service, states = _wall_service()
    fast = fast_distribution.FastDistribution(2, np.ones(12), np.full(12, 1e3), 0.05)
    x, ok, r_hic, r_int = fast(states, np.zeros(3), np.array([0.0, 0.0, 30.0, 0.0, 0.0, 0.0]), np.ones(4))
    out = fast_distribution.output_layout(2).views(fast._out)
    np.testing.assert_array_equal(out["x"], x)
    assert (out["ok"][0] >= 1.0, out["hic_residual"][0], out["internal_residual"][0]) == (ok, r_hic, r_int)
    assert np.any(x != 0.0)


@pytest.mark.parametrize("kind", ["eq5", "eq6", "filtered", "observer"])
def test_each_estimators_state_holds_what_its_layout_names(kind):
    """After an update the named parts of an estimator's state are what they say: the twist or poses it was
    given, the filter's output and the observer's estimate (both the F_e it returned)."""
    rng = np.random.default_rng(12)
    estimator = make_estimator(kind, PERIOD, 2.0, 0.01 * np.eye(3))
    samples = [(rng.normal(size=6), rng.normal(size=6), exp(rng.normal(size=3)), rng.normal(size=6))
               for _ in range(3)]
    for pose6, twist, rotation, wrench in samples:
        f_e = estimator.update(pose6, twist, rotation, wrench)
    state = estimator.state_layout.views(estimator.state)
    (pose6, twist, _, _), (before, _, _, _) = samples[-1], samples[-2]
    if kind in ("eq5", "filtered"):
        differences = EQ5_STATE.views(state["differences"]) if kind == "filtered" else state
        np.testing.assert_array_equal(differences["twist"], twist)
        assert differences["seen"][0] == 1.0
    if kind == "eq6":
        np.testing.assert_array_equal(state["pose6"], pose6)
        np.testing.assert_array_equal(state["pose6_before"], before)
        assert (state["seen"][0], state["before_dt"][0]) == (2.0, PERIOD)
    if kind == "filtered":
        np.testing.assert_array_equal(state["y"], f_e)
        assert state["started"][0] == 1.0
    if kind == "observer":
        np.testing.assert_array_equal(state["r"], f_e)
        assert state["started"][0] == 1.0
