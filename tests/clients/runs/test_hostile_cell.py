"""The hostile set sent into a running cell of four processes over Zenoh: no process dies, nothing is applied
(the pipelined run equals the in-process run sample for sample), every message is counted by its receiver."""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest
import zenoh

from clients.builders import plant_config_for
from clients.checks.hostile import HostileSet
from clients.runs.distributed import DistributedCell, StatusReader, follow
from clients.runs.in_process import InProcessCell
from clients.runs.records import merge_records
from models.cell import Cell, CellConfig
from service.cooperation.clock import SETPOINT_LAG, Clock
from service.cooperation.states import Phase
from service.cooperation.task import task_for_clock
from service.network.transport import Endpoints, open_session
from service.wire.protocol import Kind
from tests.clients.runs.test_distributed import SHORT, assert_same_run, status_of
from tests.clients.runs.test_hostile import HOSTILE_FROM

pytestmark = pytest.mark.multiprocess


class Attacker:
    """A thread on a session of its own: watches the real messages (the newest tick, replays to send) and,
    from HOSTILE_FROM on, sends the hostile set as fast as it can, every message delivered (congestion
    control BLOCK: Zenoh drops none on the way)."""

    def __init__(self, session, cell: DistributedCell, reader: StatusReader, count: int, seed: int = 11):
        self.hostile = HostileSet(Cell(CellConfig(grasp=cell.task.grasp, wall=cell.task.wall)), cell.cell, seed)
        self.reader, self.count = reader, count
        self.captured: dict[str, list[bytes]] = {}
        self.newest_tick = 0
        self.sent: Counter = Counter()
        self.sent_to: Counter = Counter()  # by key
        self.finished = threading.Event()
        self.stop = threading.Event()
        self._watch = [session.declare_subscriber(s.key, self._seen(s.key)) for s in self.hostile.streams
                       if s.kind != Kind.STATUS]
        # to the others only: this session's own subscribers watch the real messages
        self._publishers = {s.key: session.declare_publisher(s.key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                             allowed_destination=zenoh.Locality.REMOTE)
                            for s in self.hostile.streams}
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _seen(self, key: str):
        kept = self.captured.setdefault(key, [])

        def on_sample(sample: zenoh.Sample) -> None:
            message = sample.payload.to_bytes()
            kept.append(message)
            if len(message) >= 16:
                self.newest_tick = max(self.newest_tick, int.from_bytes(message[8:16], "little"))
        return on_sample

    def _run(self) -> None:
        try:
            while self.newest_tick < HOSTILE_FROM and not self.stop.is_set():
                time.sleep(0.001)
            sent = 0
            while sent < self.count and not self.stop.is_set():
                batch = min(500, self.count - sent)  # the newest tick and status counter read again each batch
                captured = {k: list(v) for k, v in self.captured.items()}
                for stream, payload, category in self.hostile.messages(batch, self.newest_tick,
                                                                       self.reader.window.newest, captured):
                    if self.stop.is_set():
                        return
                    self._publishers[stream.key].put(payload)
                    self.sent[category] += 1
                    self.sent_to[stream.key] += 1
                sent += batch
        finally:
            self.finished.set()

    def close(self) -> None:
        for entity in (*self._watch, *self._publishers.values()):
            entity.undeclare()


LONG = SHORT.model_copy(update={"name": "long", "path": SHORT.path.model_copy(update={"laps": 20, "peak_speed": 0.05})})
"""SHORT twenty times round, slower: long enough for 100 000 hostile messages at the rate an attacker reaches here."""


def test_hostile_messages_change_nothing_in_a_running_pipelined_cell(tmp_path):
    sent = _attack(tmp_path, SHORT, count=20_000)
    assert sent >= 2_000, "the task ended before the attack had begun in earnest"


@pytest.mark.slow
def test_100_000_hostile_messages_change_nothing(tmp_path):
    assert _attack(tmp_path, LONG, count=100_000) == 100_000, "the task ended before the whole set was sent"


def _attack(tmp_path, task, count: int) -> int:
    """Send up to `count` hostile messages into a pipelined cell running `task`, from a peer of its own: every
    process exits cleanly, every message is refused and counted, and the run equals the in-process run sample
    for sample. The number sent."""
    clock = Clock.PIPELINED
    reader = StatusReader()
    cell = DistributedCell(task, tmp_path, clock=clock)
    with cell:
        # the attacker: a peer of its own on the mesh (an outsider), the launcher's session beside it
        outsider = Endpoints(connect=(*cell.endpoints.values(), cell.own_endpoint), lowlatency=True)
        with cell.session() as session, open_session(outsider) as attack_session:
            attacker = Attacker(attack_session, cell, reader, count=count)
            attacker.thread.start()
            def stop_before_the_end(_time: float, phase: str) -> None:
                # the launcher stops listening at done: what is sent from settle on has time to arrive
                if phase in (Phase.SETTLE, Phase.FINAL_HOLD, Phase.DONE, Phase.STOPPED):
                    attacker.stop.set()

            try:
                follow(cell, session, timeout=600.0, progress=stop_before_the_end, reader=reader)
            finally:
                attacker.stop.set()
                attacker.thread.join(timeout=30.0)
                attacker.close()
            time.sleep(2.0)  # the last hostile messages handled before the processes stop
            # counted now, not from the files at exit: a stopping robot's last torques may come after the plant
            # has stepped on without the arm its drives then hold (refused as old: genuine, not hostile)
            counted = {role.replace("/", "-"): status_of(session, cell, role)["refused"]
                       for role in ("plant", "service", "robot/sv3x", "robot/up6")}
        codes = cell.stop()
    assert codes == {"service": 0, "robot/sv3x": 0, "robot/up6": 0, "plant": 0}
    sent = sum(attacker.sent.values())

    task = task_for_clock(task, clock)[0]
    local = InProcessCell(task, plant_config_for(task), setpoint_delay=SETPOINT_LAG[clock]).run()
    distributed = merge_records(tmp_path, task)
    assert distributed.cycles == local.cycles
    assert_same_run(local.log, distributed.log)
    records = {**counted, "launcher": dict(reader.decoder.refused)}
    receivers = {"plant": "/torques", "service": "/state", "robot-sv3x": "/sv3x", "robot-up6": "/up6",
                 "launcher": "/service/status"}  # which keys each one reads (a robot: its frames and setpoints)
    sent_to = {who: sum(n for k, n in attacker.sent_to.items() if k.endswith(tail) and (
        who.startswith("robot") == ("/sensors/" in k or "/setpoint/" in k))) for who, tail in receivers.items()}
    refused_by = {who: sum(r.values()) for who, r in records.items()}
    assert refused_by == sent_to, f"refused {refused_by}, sent {sent_to}: {records}"
    assert sum(refused_by.values()) == sent

    return sent
