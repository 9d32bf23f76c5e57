"""A client written from docs/protocol.md alone: its tables parsed into a decoder that uses nothing of tandem's
code, which must read every kind of a running cell's messages as tandem's Decoder does."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest

from service.wire.protocol import Decoder, Kind

DOC = (Path(__file__).parents[3] / "docs" / "protocol.md").read_text()
TYPES = {"u16": "H", "u32": "I", "u64": "Q", "f64": "d"}


def doc_header() -> str:
    """The header's struct format from the doc's header table (offset, type)."""
    table = DOC[DOC.index("## Header") : DOC.index("## Bodies")]
    rows = re.findall(r"^\| (\d+) \| ([^|]+) \|", table, re.M)
    fmt, at = "<", 0
    for offset, kind in rows:
        assert int(offset) == at, (offset, at)
        kind = kind.strip()
        code = "4s" if kind == "4 bytes" else TYPES[kind]
        fmt += code
        at += struct.calcsize("<" + code)
    return fmt


def doc_bodies() -> dict[int, tuple[int, list[tuple[str, int]]]]:
    """kind code -> (size [bytes], [(field, floats), ...]) from the doc's body table."""
    table = DOC[DOC.index("| kind (code) |") : DOC.index("Status (6)")]
    out = {}
    for name, code, size, fields in re.findall(r"^\| ([a-z ]+) \((\d)\) \| (\d+) \| (.+) \|$", table, re.M):
        out[int(code)] = (int(size), [(f, int(n)) for f, n in re.findall(r"([a-z_]+) \((\d+)\)", fields)])
    return out


def doc_status() -> tuple[str, dict[str, list[str]]]:
    """The status body's struct format and its codes (phase, priority, task state) from the doc's paragraph."""
    text = " ".join(DOC[DOC.index("Status (6)") : DOC.index("## What a decoder must refuse")].split())
    body = text[text.index("at offset 24") :]
    fmt = "<" + "".join("4x" if t == "4 bytes of padding" else TYPES[t]
                        for t in re.findall(r"\b(u32|u64|f64|4 bytes of padding)\b", body))
    codes = {}
    for field in ("phase", "priority", "task state"):
        listed = re.search(rf"u32 {field} \(([^)]*)\)", body).group(1)
        codes[field] = [name for _, name in sorted((int(c), n) for c, n in re.findall(r"(\d+) ([a-z_]+)", listed))]
    return fmt, codes


def doc_decode(data: bytes) -> dict:
    """The message as the doc describes it."""
    header = struct.Struct(doc_header())
    magic, version, kind, sequence, time = header.unpack_from(data)
    out = {"magic": magic, "version": version, "kind": kind, "sequence": sequence, "time": time}
    if kind == 6:
        fmt, codes = doc_status()
        phase, priority, state, solves, failures, fallbacks, pos, rot, internal = struct.unpack_from(
            fmt, data, header.size)
        out.update(phase=codes["phase"][phase], priority=codes["priority"][priority], state=codes["task state"][state],
                   solves=solves, failures=failures, fallbacks=fallbacks, position_error=pos, orientation_error=rot,
                   internal_force_error=internal)
        return out
    size, fields = doc_bodies()[kind]
    assert len(data) == size
    (out["arm"],) = struct.unpack_from("<I", data, header.size)
    floats = np.frombuffer(data, "<f8", offset=header.size + 8)
    at = 0
    for name, n in fields:
        out[name] = floats[at : at + n] if n > 1 else float(floats[at])
        at += n
    assert at == floats.size
    return out


@pytest.fixture(scope="module")
def captured() -> list[bytes]:
    """Every message of 120 lockstep ticks of the processes' own handlers (no network): frames, states,
    setpoints, torques, status; and an object state."""
    from clients.plant.node import PlantNodeConfig, PlantProcess
    from clients.robot.node import RobotNodeConfig, RobotProcess
    from service.cooperation.task import builtin_task
    from service.network.node import ServeConfig, ServiceProcess
    from service.network.transport import MemoryPublisher
    from service.wire.protocol import encode_body, message_floats

    task = builtin_task("rectangle")
    plant = PlantProcess(PlantNodeConfig(task=task))
    robots = [RobotProcess(RobotNodeConfig(task=task, arm=a)) for a in plant.arms]
    service = ServiceProcess(ServeConfig(task=task, autostart=True))
    frames, setpoints = [MemoryPublisher() for _ in robots], [MemoryPublisher() for _ in robots]
    messages = []
    for _ in range(120):
        plant.publish_frame(frames)
        for k, robot in enumerate(robots):
            frame = frames[k].sent.pop()
            state, _ = robot.on_sensors(frame, None)
            messages += [frame, state]
            service.on_state(k, state, None)
        assert service.ready()
        service.cycle(setpoints)
        messages.append(service.status_message())
        for k, robot in enumerate(robots):
            setpoint = setpoints[k].sent.pop()
            torques = robot.on_setpoint(setpoint, None)
            messages += [setpoint, torques]
            plant.on_torques(k, torques, None)
        plant.step()
    rng = np.random.default_rng(5)
    messages.append(encode_body(Kind.OBJECT_STATE, 7, 0.007, 0, rng.normal(size=message_floats(Kind.OBJECT_STATE))))
    return messages


def test_the_docs_tables_are_the_codes():
    """Sizes, field orders and codes as the doc lists them, against the code's tables."""
    from service.cooperation.states import Phase, TaskState
    from service.wire.protocol import FIELDS, HEADER, STATUS_BODY, message_size
    from solvers.priority import Priority

    assert struct.calcsize(doc_header()) == HEADER.size
    fmt, codes = doc_status()
    assert fmt.replace("4x", "I") == STATUS_BODY.format  # the padding: a u32 that must be 0
    assert codes == {"phase": list(Phase), "priority": list(Priority), "task state": list(TaskState)}
    bodies = doc_bodies()
    assert {code: size for code, (size, _) in bodies.items()} == {k.value: message_size(k) for k in FIELDS}
    assert {code: fields for code, (_, fields) in bodies.items()} == {k.value: list(f) for k, f in FIELDS.items()}


def test_a_client_from_the_doc_reads_every_kind_as_tandem_does(captured):
    decoder = Decoder()
    seen = set()
    for message in captured:
        ours, theirs = decoder.decode(message), doc_decode(message)
        assert ours is not None and theirs["magic"] == b"TNDM" and theirs["version"] == 2
        assert (theirs["kind"], theirs["sequence"], theirs["time"]) == (ours.kind, ours.sequence, ours.sim_time)
        if ours.kind != Kind.STATUS:
            assert theirs["arm"] == ours.arm
        for name, value in ours.values.items():
            np.testing.assert_array_equal(theirs[name], value, err_msg=f"{ours.kind.name}.{name}")
        seen.add(ours.kind)
    assert seen == set(Kind)


@pytest.mark.multiprocess
def test_a_client_from_the_doc_reads_a_live_cell_as_its_records_say(tmp_path):
    """Every message of a pipelined cell on the wire, captured by a subscriber to the cell's keys, read with the
    doc's decoder: as tandem reads it, and agreeing with the processes' records (the torques the plant applied,
    the grasp wrenches and object poses the service computed, the frames' ticks and true joints)."""
    import zenoh

    from clients.runs.distributed import DistributedCell, follow
    from clients.runs.records import merge_records, plant_truth
    from service.cooperation.clock import Clock
    from service.network.node import ServeConfig
    from service.network.transport import query
    from service.recording.row_file import read_rows
    from tests.clients.runs.test_distributed import SHORT, status_of, wait_until

    captured: list[tuple[str, bytes]] = []
    per_tick = ("/plant/sensors/", "/state", "/service/setpoint/", "/torques")  # service.wire.protocol.key
    cell = DistributedCell(SHORT, tmp_path, cell="doclive", clock=Clock.PIPELINED, autostart=False)
    with cell, cell.session() as session:
        sub = session.declare_subscriber(f"tandem/{cell.cell}/*/**", zenoh.handlers.Callback(
            lambda sample: captured.append((str(sample.key_expr), sample.payload.to_bytes())), indirect=True))
        try:
            # the task starts once the capture has every stream of a tick: the cell holds the box meanwhile
            wait_until(lambda: (s := status_of(session, cell, "service")) and s["state"] == "waiting", 60.0,
                       "the service to see the arms")
            wait_until(lambda: all(any(kind in k for k, _ in captured[-400:]) for kind in per_tick), 60.0,
                       "the capture to see every stream of a tick")
            query(session, f"tandem/{cell.cell}/service/query/command", {"command": "start"})
            assert follow(cell, session, 300.0) == "done"
        finally:
            sub.undeclare()
        assert set(cell.stop().values()) == {0}
    wire = [(k, m) for k, m in captured if "/alive/" not in k and "/query/" not in k and "/who" not in k]
    # a publisher may still drop what a slow subscriber's link cannot take (Zenoh's congestion control);
    # every message captured is checked
    assert len(wire) > 300, len(wire)

    decoder, seen = Decoder(), {}
    for key_expr, message in wire:
        ours, theirs = decoder.decode(message), doc_decode(message)
        assert ours is not None, key_expr
        assert (theirs["kind"], theirs["sequence"], theirs["time"]) == (ours.kind, ours.sequence, ours.sim_time)
        for name, value in ours.values.items():
            np.testing.assert_array_equal(theirs[name], value, err_msg=f"{ours.kind.name}.{name}")
        seen.setdefault(theirs["kind"], []).append(theirs)
    # the streams of every tick always reach the capture; the sparse ones (object state, status) were missed
    # whole on a loaded machine, so they are checked when captured (tests above decode every kind offline)
    assert {Kind.SENSOR_FRAME.value, Kind.ARM_STATE.value, Kind.ARM_SETPOINT.value,
            Kind.TORQUE_COMMAND.value} <= set(seen), sorted(seen)

    plant_rows = read_rows(tmp_path / "plant.mcap")
    truth = plant_truth(plant_rows, 2, 6)
    at_tick = {int(t): i for i, t in enumerate(truth["tick"])}
    service = read_rows(tmp_path / "service.mcap").columns
    cycle_of = {int(t): i for i, t in enumerate(service["tick"])}
    run = merge_records(tmp_path, SHORT)
    period = ServeConfig(task=SHORT).period

    frames = seen[Kind.SENSOR_FRAME.value]
    assert all(abs(f["time"] - f["sequence"] * period) < 1e-9 for f in frames)
    for f in frames[::50]:
        np.testing.assert_allclose(f["q"], truth["true_q"][at_tick[f["sequence"]], f["arm"]], atol=2e-3)
    torques = [m for m in seen[Kind.TORQUE_COMMAND.value] if m["sequence"] in at_tick]
    assert len(torques) > 50
    for m in torques:  # what the plant applied on that tick is what the controller sent for it
        np.testing.assert_array_equal(truth["torques"][at_tick[m["sequence"]], m["arm"]], m["torques"])
    setpoints = [m for m in seen[Kind.ARM_SETPOINT.value] if m["sequence"] in cycle_of]
    assert len(setpoints) > 50
    for m in setpoints:
        np.testing.assert_allclose(m["wrench"], service["grasp_command"][cycle_of[m["sequence"]], m["arm"]],
                                   rtol=0, atol=1e-9)
    objects = seen.get(Kind.OBJECT_STATE.value, [])
    for m in objects:
        i = cycle_of[m["sequence"]]
        np.testing.assert_allclose(m["pose"][:3], service["object_pose"][i][:3, 3], rtol=0, atol=1e-12)
    statuses = seen[Kind.STATUS.value]
    assert statuses[-1]["phase"] == "done"
    assert max(s["solves"] for s in statuses) == run.qp_solves
