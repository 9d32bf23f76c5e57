"""A link of the cell delayed, lossy (TCP-like: late bytes, head-of-line blocking) or cut off by a forwarder
(clients/checks/link_faults.py) between the UP6's controller and the service: the pipelined cell completes
with the clean run's figures; real time completes or stops by rule, never freezes."""

from __future__ import annotations

import json
import time

import pytest

from clients.builders import plant_config_for
from clients.checks.link_faults import Forwarder
from clients.runs.distributed import DistributedCell, follow
from clients.runs.in_process import InProcessCell
from clients.runs.records import merge_records
from service.cooperation.clock import SETPOINT_LAG, Clock
from service.cooperation.task import task_for_clock
from tests.clients.runs.test_distributed import SHORT, assert_same_run, status_of, wait_until
from tests.clients.runs.test_faults import LAPS

pytestmark = pytest.mark.multiprocess


def _through_a_forwarder(tmp_path, clock: Clock, name: str, task=SHORT, **faults) -> tuple[DistributedCell, Forwarder]:
    cell = DistributedCell(task, tmp_path, cell=name, clock=clock)
    host, port = cell.endpoints["service"].removeprefix("tcp/").rsplit(":", 1)
    forwarder = Forwarder((host, int(port)), **faults)
    cell.route("robot/up6", "service", forwarder.endpoint)
    return cell, forwarder


def _clean_run(clock: Clock):
    task = task_for_clock(SHORT, clock)[0]
    return task, InProcessCell(task, plant_config_for(task), setpoint_delay=SETPOINT_LAG[clock]).run()


def test_the_up6_reaches_the_service_only_through_the_forwarder(tmp_path):
    """With the link stalled, the service hears nothing of the UP6 (gossip would have linked them directly)."""
    cell, forwarder = _through_a_forwarder(tmp_path, Clock.PIPELINED, "routed", task=LAPS)  # a move a poll sees
    with forwarder, cell, cell.session() as session:
        wait_until(lambda: (s := status_of(session, cell, "service")) and s["phase"] == "move", 120.0, "the move")
        forwarder.stall()
        time.sleep(0.3)
        before = wait_until(lambda: status_of(session, cell, "plant"), 30.0, "the plant's status")["tick"]
        time.sleep(0.5)
        after = wait_until(lambda: status_of(session, cell, "plant"), 30.0, "the plant's status")["tick"]
        assert after == before  # the cell waits for the UP6's state
        forwarder.resume()
        assert follow(cell, session, 300.0) == "done"
        assert forwarder.stats()["to_target"]["bytes"] > 100_000
        assert set(cell.stop().values()) == {0}


@pytest.mark.parametrize("faults", [{"delay_s": 0.002}, {"loss": 0.05, "retransmit_s": 0.2}],
                         ids=["delay 2 ms", "loss 5 %, 200 ms"])
def test_a_pipelined_cell_on_a_slow_link_completes_with_the_clean_figures(tmp_path, faults):
    """The fault for the first 5 s of wall time (the loss: some 25 retransmits of 200 ms), then a clean link."""
    cell, forwarder = _through_a_forwarder(tmp_path, Clock.PIPELINED, "slow", **faults)
    with forwarder, cell, cell.session() as session:
        started = time.monotonic()
        wait_until(lambda: (s := status_of(session, cell, "plant")) and s["tick"] > 0, 120.0, "the first tick")
        ticks = []
        while time.monotonic() - started < 5.0 and (s := status_of(session, cell, "service")) and s["phase"] != "done":
            ticks.append(wait_until(lambda: status_of(session, cell, "plant"), 30.0, "the plant's status")["tick"])
            time.sleep(0.5)
        forwarder.delay_s, forwarder.loss = 0.0, 0.0
        assert follow(cell, session, 600.0) == "done"
        assert set(cell.stop().values()) == {0}
    assert len(set(ticks)) == len(ticks), f"the cell stood still under the fault: {ticks}"
    if "loss" in faults:
        assert forwarder.stats()["to_target"]["lost"] + forwarder.stats()["to_client"]["lost"] > 0
    task, local = _clean_run(Clock.PIPELINED)
    distributed = merge_records(tmp_path, task)
    assert not distributed.missing and distributed.cycles == local.cycles
    assert_same_run(local.log, distributed.log)


def test_a_real_time_cell_on_a_lossy_link_ends_by_rule(tmp_path):
    """5 % loss with 200 ms retransmits all along: the task ends (done, or a safe stop that names its reason);
    the launcher is never left waiting."""
    cell, forwarder = _through_a_forwarder(tmp_path, Clock.REALTIME, "rtloss", loss=0.05, retransmit_s=0.2)
    with forwarder, cell, cell.session() as session:
        assert follow(cell, session, 120.0) == "done"
        assert set(cell.stop().values()) == {0}
    report = json.loads((tmp_path / "service.json").read_text())
    assert report["state"] == "done" and report["final"], report["state"]
