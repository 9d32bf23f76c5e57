"""The wire protocol: round trips, and every malformed message refused and counted (property-based)."""

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.cooperation.states import Phase, TaskState
from service.wire.protocol import (
    FIELDS,
    HEADER,
    MAGIC,
    STATUS_BODY,
    VERSION,
    Decoder,
    Kind,
    ProtocolError,
    encode,
    key,
    message_size,
)
from solvers.priority import Priority

ARM_KINDS = list(FIELDS)


def _values(kind, rng):
    return {name: rng.normal(size=n) if n > 1 else float(rng.normal()) for name, n in FIELDS[kind]}


def _status():
    return {"phase": Phase.MOVE, "priority": Priority.HIC_FIRST, "state": TaskState.RUNNING, "solves": 10,
            "failures": 1, "fallbacks": 1,
            "position_error": 1e-4, "orientation_error": 2e-4, "internal_force_error": 0.3}


def _message(kind, seed=0):
    rng = np.random.default_rng(seed)
    if kind == Kind.STATUS:
        return encode(kind, 7, 1.25, **_status())
    return encode(kind, 7, 1.25, arm=1, **_values(kind, rng))


@pytest.mark.parametrize("kind", list(Kind))
def test_round_trip(kind):
    data = _message(kind, seed=3)
    assert len(data) == message_size(kind)
    decoder = Decoder()
    msg = decoder.decode(data)
    assert msg is not None and msg.kind == kind and msg.sequence == 7 and msg.sim_time == 1.25
    if kind == Kind.STATUS:
        assert msg.values == _status()
    else:
        expected = _values(kind, np.random.default_rng(3))
        for name in expected:
            np.testing.assert_array_equal(msg.values[name], expected[name])
        assert msg.arm == 1
    assert decoder.accepted == 1 and not decoder.refused


@given(kind=st.sampled_from(list(Kind)), cut=st.integers(1, 600))
@settings(max_examples=200, deadline=None)
def test_truncated_or_extended_is_refused(kind, cut):
    data = _message(kind)
    decoder = Decoder()
    short = data[: max(0, len(data) - cut)]
    assert decoder.decode(short) is None
    assert decoder.decode(data + b"\0" * cut) is None
    assert decoder.refused["size"] == 2 and decoder.accepted == 0


@given(kind=st.sampled_from(list(Kind)), version=st.integers(0, 65535), bad_kind=st.integers(0, 65535))
@settings(max_examples=200, deadline=None)
def test_wrong_version_kind_or_magic_is_refused(kind, version, bad_kind):
    data = bytearray(_message(kind))
    decoder = Decoder(kind)  # a receiver expects its kind; another kind of the same size is not it
    if version != VERSION:
        wrong = bytearray(data)
        struct.pack_into("<H", wrong, 4, version)
        assert decoder.decode(bytes(wrong)) is None and decoder.refused["version"] == 1
    if bad_kind != kind:
        wrong = bytearray(data)
        struct.pack_into("<H", wrong, 6, bad_kind)
        assert decoder.decode(bytes(wrong)) is None and decoder.refused["kind"] == 1
    wrong = bytearray(data)
    wrong[:4] = b"XXXX"
    assert decoder.decode(bytes(wrong)) is None and decoder.refused["magic"] == 1
    assert decoder.accepted == 0


def test_a_decoder_refuses_kinds_it_does_not_expect():
    decoder = Decoder(Kind.TORQUE_COMMAND)
    assert decoder.decode(_message(Kind.ARM_STATE)) is None and decoder.refused["kind"] == 1
    assert decoder.decode(_message(Kind.TORQUE_COMMAND)) is not None


@pytest.mark.parametrize("kind", ARM_KINDS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_in_every_field_is_refused(kind, bad):
    data = _message(kind)
    decoder = Decoder()
    n_values = (len(data) - HEADER.size - 8) // 8
    for i in range(n_values):
        wrong = bytearray(data)
        struct.pack_into("<d", wrong, HEADER.size + 8 + 8 * i, bad)
        assert decoder.decode(bytes(wrong)) is None
    time_bad = bytearray(data)
    struct.pack_into("<d", time_bad, 16, bad)
    assert decoder.decode(bytes(time_bad)) is None
    assert decoder.refused["nonfinite"] == n_values + 1 and decoder.accepted == 0

@pytest.mark.parametrize("huge", [2.0**1010, -(2.0**1015), np.finfo(float).max, -np.finfo(float).max])
def test_a_huge_finite_number_is_kept_where_a_nonfinite_one_is_refused(huge):
    """The finiteness check reads each number's last byte first; a finite number from 2**1009 up has the
    same last byte as infinity and NaN, and must pass the exact check behind it, both ways."""
    from service.wire.protocol import encode_body

    body = np.zeros(6)
    body[2] = huge
    data = encode_body(Kind.TORQUE_COMMAND, 3, 0.003, 1, body)
    msg = Decoder().decode(data)
    assert msg is not None and msg.body[2] == huge
    body[4] = np.nan
    with pytest.raises(ProtocolError, match="finite"):
        encode_body(Kind.TORQUE_COMMAND, 3, 0.003, 1, body)
    wrong = bytearray(data)
    struct.pack_into("<d", wrong, HEADER.size + 8 + 8 * 4, np.inf)
    decoder = Decoder()
    assert decoder.decode(bytes(wrong)) is None and decoder.refused["nonfinite"] == 1



@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_status_with_a_nonfinite_error_is_refused(bad):
    data = bytearray(_message(Kind.STATUS))
    struct.pack_into("<d", data, HEADER.size + STATUS_BODY.size - 24, bad)  # the position error
    decoder = Decoder()
    assert decoder.decode(bytes(data)) is None and decoder.refused["nonfinite"] == 1


def test_encoder_refuses_bad_input():
    with pytest.raises(ProtocolError, match="TORQUE_COMMAND.torques must have 6 numbers, got 5"):
        encode(Kind.TORQUE_COMMAND, 0, 0.0, torques=np.zeros(5))
    with pytest.raises(ProtocolError, match="finite"):
        encode(Kind.TORQUE_COMMAND, 0, 0.0, torques=np.r_[np.zeros(5), np.nan])
    with pytest.raises(ProtocolError, match="missing field 'dq'"):
        encode(Kind.SENSOR_FRAME, 0, 0.0, q=np.zeros(6))


def test_status_codes_are_the_documented_ones():
    """The status message's phase, priority and task state codes (docs/protocol.md): each member's index in its
    enum, a member or its value as a plain str encoding alike, and decoding to the member."""
    phases = ("hold", "squeeze", "move", "settle", "final_hold", "done", "stopped")
    priorities = ("hic_first", "internal_first", "weighted", "switched")
    states = ("idle", "waiting", "running", "paused", "stopped", "done")
    assert tuple(Phase) == phases and tuple(Priority) == priorities and tuple(TaskState) == states
    decoder = Decoder(Kind.STATUS)
    for code, state in enumerate(states):
        data = encode(Kind.STATUS, 7, 1.25, **{**_status(), "state": state})
        assert struct.unpack_from("<I", data, HEADER.size + 8)[0] == code
        assert decoder.decode(data).values["state"] is TaskState(state)
    unknown = bytearray(data)
    struct.pack_into("<I", unknown, HEADER.size + 8, len(states))
    assert decoder.decode(bytes(unknown)) is None and decoder.refused["kind"] == 1
    decoder = Decoder(Kind.STATUS)
    for code, phase in enumerate(phases):
        for other, priority in enumerate(priorities):
            values = {**_status(), "phase": phase, "priority": priority}
            data = encode(Kind.STATUS, 7, 1.25, **values)
            assert data == encode(Kind.STATUS, 7, 1.25, **{**values, "phase": Phase(phase),
                                                            "priority": Priority(priority)})
            assert data[HEADER.size:] == STATUS_BODY.pack(code, other, 2, 0, 10, 1, 1, 1e-4, 2e-4, 0.3)
            msg = decoder.decode(data)
            assert msg.values["phase"] is Phase(phase) and msg.values["priority"] is Priority(priority)
    with pytest.raises(ProtocolError, match="phase must be one of hold, squeeze, .*got 'resting'"):
        encode(Kind.STATUS, 7, 1.25, **{**_status(), "phase": "resting"})
    with pytest.raises(ProtocolError, match="priority must be one of hic_first, .*got 'fastest'"):
        encode(Kind.STATUS, 7, 1.25, **{**_status(), "priority": "fastest"})


def test_keys():
    assert key("cell1", Kind.TORQUE_COMMAND, "up6") == "tandem/cell1/robot/up6/torques"
    assert key("cell1", Kind.STATUS) == "tandem/cell1/service/status"
    assert MAGIC == b"TNDM" and HEADER.size == 24
    with pytest.raises(ValueError, match="per arm"):
        key("cell1", Kind.ARM_STATE)


def test_the_reference_document_states_the_sizes_the_code_has():
    import re
    from pathlib import Path

    text = (Path(__file__).parents[3] / "docs" / "protocol.md").read_text()
    table = {int(code): int(size) for code, size in re.findall(r"\| [a-z ]+ \((\d)\) \| (\d+) \|", text)}
    status = re.search(r"Status \(6\), (\d+) bytes", text)
    table[6] = int(status.group(1))
    assert table == {k.value: message_size(k) for k in Kind}


def test_protocol_benchmark_reports_every_kind():
    from clients.bench.protocol import bench_protocol

    report = bench_protocol(repeats=200)
    assert set(report["kinds"]) == {k.name.lower() for k in Kind}
    for name, r in report["kinds"].items():
        assert 0 < r["encode_median_us"] <= r["encode_p99_us"] and 0 < r["decode_median_us"] <= r["decode_p99_us"]
        assert r["bytes"] in {message_size(k) for k in Kind}
        assert (r.get("encode_body_median_us", 0.0) > 0.0) == (name != "status")  # every arm kind's body path


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-4.0, 4.0), min_size=3, max_size=3))
def test_poses_survive_the_wire(rotvec):
    """Quaternion on the wire: every rotation (near pi too) comes back to 1e-15, w >= 0, and the compiled
    conversion gives models.so3's quaternion (equal values; a -0.0 may come out as 0.0)."""
    from models.so3 import exp, matrix_from_quaternion, quaternion_from_matrix
    from service.wire.messages import ArmSetpoint

    rotation = exp(np.array(rotvec))
    q = quaternion_from_matrix(rotation)
    assert q[0] >= 0.0 and abs(np.linalg.norm(q) - 1.0) < 1e-15
    np.testing.assert_allclose(matrix_from_quaternion(q), rotation, atol=2e-15)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, [0.1, -0.2, 0.3]
    setpoint = ArmSetpoint(pose, np.zeros(6), np.zeros(6), np.zeros(6))
    body = setpoint.wire_body()
    np.testing.assert_array_equal(body[3:7], q)
    np.testing.assert_allclose(ArmSetpoint.from_wire_body(body).pose, pose, atol=2e-15)


def test_arm_messages_round_trip_through_the_decoder(rng):
    from service.wire.messages import ArmSetpoint, ArmState
    from service.wire.protocol import encode_body

    pose = np.eye(4)
    pose[:3, 3] = rng.normal(size=3)
    state = ArmState(pose, rng.normal(size=6), rng.normal(size=6), rng.normal(size=(6, 6)), -np.ones(6), np.ones(6))
    msg = Decoder(Kind.ARM_STATE).decode(encode_body(Kind.ARM_STATE, 1, 0.0, 1, state.wire_body()))
    np.testing.assert_array_equal(msg.values["torque_map"], state.torque_map.ravel())  # J^T row by row
    back = ArmState.from_wire_body(msg.body)
    for name in ("pose", "twist", "wrench", "torque_map", "torque_low", "torque_high"):
        np.testing.assert_array_equal(getattr(back, name), getattr(state, name), err_msg=name)
    np.testing.assert_array_equal(back.vector(), state.vector())
    setpoint = ArmSetpoint(pose, rng.normal(size=6), rng.normal(size=6), rng.normal(size=6))
    msg = Decoder(Kind.ARM_SETPOINT).decode(encode_body(Kind.ARM_SETPOINT, 1, 0.0, 0, setpoint.wire_body()))
    np.testing.assert_array_equal(msg.values["acceleration"], setpoint.acceleration)
    back = ArmSetpoint.from_wire_body(msg.body)
    for name in ("pose", "twist", "acceleration", "wrench"):
        np.testing.assert_array_equal(getattr(back, name), getattr(setpoint, name), err_msg=name)


def test_encode_body_refuses_a_wrong_size_or_a_non_finite_number():
    from service.wire.protocol import encode_body

    with pytest.raises(ProtocolError, match="67 numbers"):
        encode_body(Kind.ARM_STATE, 1, 0.0, 0, np.zeros(66))
    body = np.zeros(67)
    body[40] = np.nan
    with pytest.raises(ProtocolError, match="finite"):
        encode_body(Kind.ARM_STATE, 1, 0.0, 0, body)
    with pytest.raises(ProtocolError, match="status"):
        encode_body(Kind.STATUS, 1, 0.0, 0, np.zeros(3))
