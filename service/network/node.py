"""The coordination service as a process (`tandem serve`): arm states in over Zenoh, setpoints out.

It cycles when every live arm's state for the same plant tick has arrived,
so it needs no clock of its own: in lockstep and pipelined the plant is the
clock and every tick is cycled on in order, in real time the newest complete
tick is taken. It owns its cell (a second
service is refused), answers status, config and command queries between
cycles, and stops the task safely when an arm's liveliness token goes.
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.cell import Cell, CellConfig
from models.errors import ConfigError
from models.so3 import quaternion_from_matrix
from service.cooperation.clock import Clock
from service.cooperation.states import Phase
from service.cooperation.task import REALTIME_INTERNAL_KI, TaskConfig, task_for_clock
from service.coordination.coordinator import CoordinationService, CycleRecord
from service.network.transport import (
    WHO,
    Endpoints,
    Inbox,
    LoopMeter,
    Presence,
    TransportError,
    alive_key,
    declare_who,
    freeze_startup_objects,
    latency_stats,
    open_session,
    query,
    recent_samples,
    reply_json,
    send_stamp,
    stop_on_signals,
)
from service.recording.row_file import RowFile
from service.recording.snapshot import JsonSnapshot
from service.wire.admission import SequenceWindow, Stream
from service.wire.bounds import WireBounds
from service.wire.messages import ArmState, prepare_wire_codecs
from service.wire.protocol import Decoder, Kind, encode, encode_body, key, query_key, refusals

STATUS_EVERY = 50
"""Cycles between two status messages (and at every phase change)."""
OBJECT_EVERY = 10
"""Cycles between two object states (the object's pose, twist and wrenches as the service synthesized them)."""
WATCHDOG_GRACE = 0.5
"""[s] of wall time after the first cycle before the real-time watchdog judges the arms' states: the processes'
first real-time frames carry one-time work (a state 20 periods late then is a slow start, not a stall)."""
HELD_GRACE = 0.05
"""[s] between a robot's held token and the safe stop it causes: time for a loss it answers to be heard first."""
STATUS_INTERVAL = 0.2
"""[s] of wall time at most between two status messages, whether the service cycles or not (a task done, a
cell stalled): a subscriber that lost one learns the state soon after."""

PEERS_TIMEOUT = 5.0
"""[s] at most that a starting service with named peers waits for each to answer (check_owner)."""
ASK_TIMEOUT = 0.5
"""[s] at most for one round of the processes' answers."""

WATCHDOG_TICKS = 20
"""[periods] of wall time without an arm's states, while another arm's come, before a real-time service counts
that arm lost."""

PENDING_TICKS = 64
"""States kept per arm for ticks not cycled on yet (real time: one arm's may arrive before the other's)."""


@dataclass
class ServeConfig:
    """One service process: the task, the cell's name on the network, where to find the others.

    autostart: start the task at the first complete tick (else wait for `tandem task start`);
    record: a folder to write this process's part of the run log to, at exit.
    """

    task: TaskConfig
    cell: str = "cell"
    endpoints: Endpoints = field(default_factory=Endpoints)
    autostart: bool = False
    record: Path | None = None
    period: float = 0.001
    owner_timeout: float = 1.0  # [s] at most, to learn whether the cell already has a service (check_owner)
    clock: Clock = Clock.LOCKSTEP  # pipelined, realtime: the gain for late setpoints (task_for_clock)

    def __post_init__(self):
        self.clock = Clock(self.clock)  # a plain str names one too


class ServiceProcess:
    """The state of the running service between messages (one thread: the process's main thread)."""

    def __init__(self, config: ServeConfig):
        self.config = config
        cell = Cell(CellConfig(grasp=config.task.grasp, wall=config.task.wall))
        self.arms = [s.name for s in cell.specs]
        task, note = task_for_clock(config.task, config.clock)
        if note is not None:
            print(note, flush=True)
        self.service = CoordinationService.for_cell(task, cell, config.period)
        bounds = WireBounds.for_cell(cell)
        # each arm's states: past the newest taken by a bounded jump (in real time, and the ticks of the wall
        # clock since): a state far ahead is refused, never adopted
        period = config.period if config.clock == Clock.REALTIME else None
        self.streams = [Stream(Decoder(Kind.ARM_STATE, arm=k, bounds=bounds), SequenceWindow(period=period))
                        for k in range(len(self.arms))]
        prepare_wire_codecs()  # before the cell can see this process: the first cycle must not wait for a compiler
        # per arm: the states of ticks newer than the last cycle, tick -> (sim time, wire body), and the body
        # each arm was last cycled with (a lost arm's stands in for it); the cycle reads the bodies as they came
        self.pending: list[dict[int, tuple[float, np.ndarray]]] = [{} for _ in self.arms]
        self.current: list[np.ndarray | None] = [None] * len(self.arms)
        self._tick: int | None = None  # the tick ready() found for the next cycle
        self._newest = config.clock == Clock.REALTIME  # ready() takes the newest complete tick, not the oldest
        self.dropped_states = 0  # states dropped unused: one arm more than PENDING_TICKS ahead of another
        self.lost: set[int] = set()
        self.held_since: dict[int, float] = {}  # arms whose controller said it holds, and since when [s, wall]
        self.state_at = [0.0] * len(self.arms)  # [s] wall time each arm's newest state was taken
        self.cycled_at = 0.0  # [s] wall time of the last cycle
        self.first_cycled_at = 0.0  # [s] and of the first
        self.last_tick = -1
        self.cycles = 0
        self.meter = LoopMeter()
        self.record_file: RowFile | None = None  # the cycles' rows, written as they go
        self.snapshot: JsonSnapshot | None = None  # service.json, rewritten every second
        if config.record is not None:
            config.record.mkdir(parents=True, exist_ok=True)
            columns = [("tick", ()), ("t", ()), *CycleRecord.row_columns(len(self.arms))]
            self.record_file = RowFile(config.record / "service.mcap", columns, text=CycleRecord.TEXT, name="service")
            self.snapshot = JsonSnapshot(config.record / "service.json")
        self.events: list[str] = [] if note is None else [note]
        self.latency_us = recent_samples()  # robot -> service [us]
        self.status_sequence = 0
        self.last_record = None
        self.object_publisher = None  # where the object state goes every OBJECT_EVERY cycles, once on the network
        self.last_setpoints: list | None = None  # the last cycle's setpoint bodies (views of its outputs)
        self.final_setpoints: list | None = None  # copies of them once the task is done: the final hold
        self._last_phase = None

    # ---- messages
    def on_state(self, arm: int, payload: bytes, sent_ns: int | None) -> None:
        """Keep arm `arm`'s state (from its key) of a tick newer than the last cycle, if it is valid, of that arm
        and within its stream's window: refused and counted otherwise."""
        msg = self.streams[arm].read(payload, past=self.last_tick)  # a tick cycled on already is old
        if msg is None:
            return
        if sent_ns is not None:
            self.latency_us.append((time.monotonic_ns() - sent_ns) * 1e-3)
        self.state_at[arm] = time.monotonic()
        pending = self.pending[arm]
        pending[msg.sequence] = (msg.sim_time, msg.body)
        if len(pending) > PENDING_TICKS:  # an arm far ahead of another: its oldest cannot be cycled on
            del pending[min(pending)]
            self.dropped_states += 1

    def refused(self) -> dict[str, int]:
        """The states refused, by reason, over every arm's stream."""
        return refusals(s.decoder for s in self.streams)

    def ready(self) -> bool:
        """Every live arm has a state of one tick newer than the last cycle (in real time the newest such tick
        is taken; otherwise the oldest, so that every tick is cycled on: pipelined, the next tick's states may
        come before this tick's cycle), and a lost arm has a last state to stand in for it."""
        self._tick = None
        live = [k for k in range(len(self.arms)) if k not in self.lost]
        if not live or any(self.current[k] is None and not self.pending[k] for k in self.lost):
            return False
        common = set(self.pending[live[0]])
        for k in live[1:]:
            common.intersection_update(self.pending[k])
        self._tick = (max(common) if self._newest else min(common)) if common else None
        return self._tick is not None

    def cycle(self, publishers: list) -> None:
        """One control cycle on the states of the tick ready() found; setpoints published with it, the row kept."""
        tick = self._tick
        if tick is None:
            raise RuntimeError("cycle() needs ready() to have found a tick every live arm has")
        self._tick = None
        live = [k for k in range(len(self.arms)) if k not in self.lost]
        t = self.pending[live[0]][tick][0]
        for k, pending in enumerate(self.pending):
            if tick in pending:
                self.current[k] = pending[tick][1]
            elif self.current[k] is None:  # a lost arm that was never cycled on: its newest state stands in
                self.current[k] = pending[max(pending)][1]
        for pending in self.pending:
            for old in [s for s in pending if s <= tick]:
                del pending[old]
        bodies = list(self.current)
        ticks = tick - self.last_tick if self.last_tick >= 0 else 1  # real time: more than one after a skip
        self.last_tick = tick
        self.cycled_at = time.monotonic()
        if self.cycles == 0:
            self.first_cycled_at = self.cycled_at
        service = self.service
        if service.supervisor is None:
            service.start([ArmState.from_wire_body(b) for b in bodies], running=self.config.autostart)
            for k in sorted(self.lost):  # lost before the task began: it stops at once
                service.safe_stop(f"lost the {self.arms[k]} robot controller")
        if service.done:  # the task is over: every state answered with its last setpoints, the final hold
            if self.final_setpoints is None and self.last_setpoints is not None:
                self.final_setpoints = [np.array(body) for body in self.last_setpoints]
            for k in live if self.final_setpoints is not None else ():
                publishers[k].put(encode_body(Kind.ARM_SETPOINT, tick, t, k, self.final_setpoints[k]))
            return  # unstamped: the setpoint latency counts the task's cycles only, not the hold's repeats
        self.meter.tick()
        setpoints, record = service.cycle_bodies(bodies, ticks)
        for k in live:
            publishers[k].put(encode_body(Kind.ARM_SETPOINT, tick, t, k, setpoints[k]),
                              attachment=send_stamp(tick))
        if self.object_publisher is not None and self.cycles % OBJECT_EVERY == 0:
            self.object_publisher.put(encode_body(Kind.OBJECT_STATE, tick, t, 0, object_state_body(record)))
        self.cycles += 1
        self.last_record = record
        self.last_setpoints = setpoints
        if self.record_file is not None:
            self.record_file.append(tick, t, *record)

    def status(self) -> dict:
        """What `tandem status` shows: task state, phase, errors, counters, rates."""
        s = self.service
        sup = s.supervisor
        c = s.distributor.counters
        return {
            "role": "service", "pid": os.getpid(), "cpu_s": time.process_time(), "host": socket.gethostname(),
            "cell": self.config.cell,
            "task": s.task.name, "state": s.state, "phase": s.phase or "idle",
            "task_time_s": s.task_clock.time, "active_priority": s.priority, "priority": s.task.priority,
            "stop_reason": sup.stop_reason if sup else None, "lost_arms": [self.arms[k] for k in sorted(self.lost)],
            "cycles": self.cycles, "last_tick": self.last_tick, "lost_ticks": s.lost_ticks,
            "dropped_states": self.dropped_states, "state_lag_ticks": self.state_lag(), "loop": self.meter.report(),
            "qp": {"solves": c.solves, "failures": c.failures, "fallbacks": c.fallbacks, "fast_path": c.fast},
            "refused": self.refused(), "state_latency_us": latency_stats(self.latency_us),
            "events": self.events[-10:], "forces": self._forces(),
        }

    def _forces(self) -> dict | None:
        """The last cycle's forces [N]: squeeze desired and measured, the object's z wrench, F_e estimate."""
        r = self.last_record
        if r is None:
            return None
        return {"squeeze_desired": float(r.squeeze_desired), "squeeze_measured": float(r.squeeze_measured),
                "object_force_z": float(r.object_wrench[2]), "env_estimate": [float(v) for v in r.env_estimate[:3]],
                "grasp_command_z": [float(w[2]) for w in r.grasp_command]}

    def status_message(self) -> bytes:
        s = self.service
        phase = s.phase or Phase.HOLD
        c = s.distributor.counters
        self.status_sequence += 1
        return encode(Kind.STATUS, self.status_sequence, s.task_clock.real_time, phase=phase, priority=s.task.priority,
                      state=s.state, solves=c.solves, failures=c.failures, fallbacks=c.fallbacks,
                      position_error=s.last_errors[0], orientation_error=s.last_errors[1],
                      internal_force_error=s.last_errors[2])

    def answer(self, name: str, query) -> None:
        """Reply to a status, config or command query (between cycles)."""
        cell = self.config.cell
        k = query_key(cell, "service", name)
        if name == "status":
            reply_json(query, k, self.status())
            return
        body = query.payload.to_string() if query.payload is not None else ""
        try:
            request = json.loads(body) if body else {}
        except json.JSONDecodeError:
            reply_json(query, k, error=f"{name}: the request must be JSON, got {body[:80]!r}")
            return
        try:
            if name == "config":
                settings = self.service.settings() if not request else self.change_settings(request)
                reply_json(query, k, {"settings": settings, "applied_at_cycle": self.cycles})
            else:
                if self.service.supervisor is None:
                    raise ConfigError(f"{request.get('command')}: the service has not seen the arms yet")
                state = self.service.command(request.get("command", ""))
                self.events.append(f"command {request.get('command')} at cycle {self.cycles}")
                reply_json(query, k, {"state": state})
        except ConfigError as err:
            reply_json(query, k, error=str(err))

    def change_settings(self, request: dict) -> dict:
        """The config query's change, validated (ConfigError, nothing applied) and applied at this cycle
        boundary; pipelined and in real time the internal-force integral gain stays within what late setpoints
        tolerate."""
        gains = request.get("gains") if isinstance(request, dict) else None
        if self.config.clock != Clock.LOCKSTEP and isinstance(gains, dict):
            ki = gains.get("internal_ki")
            if isinstance(ki, (int, float)) and ki > REALTIME_INTERNAL_KI:
                raise ConfigError(f"settings: gains.internal_ki must be at most {REALTIME_INTERNAL_KI:g} /s on the "
                                  f"{self.config.clock} clock (setpoints apply a tick late or more), got {ki:g}")
        settings = self.service.change_settings(request)
        self.events.append(f"settings changed: {json.dumps(request)}")
        return settings

    def lose(self, arm: int, why: str = "robot controller") -> None:
        """An arm's process is gone or silent: stop the task safely (its last state stands in for it, so the
        other arms go on being answered, holding)."""
        if arm in self.lost:
            return
        self.lost.add(arm)
        self.events.append(f"lost the {self.arms[arm]} {why} at cycle {self.cycles}")
        self.service.safe_stop(f"lost the {self.arms[arm]} {why}")

    def held(self, arm: int) -> None:
        """An arm's controller is in its safe hold (it declared its held token): it takes no more setpoints, so
        the task stops safely, HELD_GRACE later (watch): a hold that answers a peer's loss leaves the loss, whose
        token may come later, as the stop's reason."""
        self.events.append(f"the {self.arms[arm]} robot controller went into its safe hold at cycle {self.cycles}")
        self.held_since.setdefault(arm, time.monotonic())

    def lose_plant(self) -> None:
        """The plant's process is gone: no state will come; the task stops safely and the status says why."""
        self.events.append(f"lost the plant at cycle {self.cycles}")
        self.service.safe_stop("lost the plant")

    def watch(self, now: float) -> None:
        """A held arm's stop, once its grace is over; real time: an arm whose states have stopped for
        WATCHDOG_TICKS periods while another arm's came is lost (a stalled or cut-off controller): the task stops
        safely instead of waiting for it."""
        for arm, since in list(self.held_since.items()):
            if now - since >= HELD_GRACE:
                del self.held_since[arm]
                self.service.safe_stop(f"the {self.arms[arm]} robot controller is in its safe hold")
        if not self._newest or self.last_tick < 0 or now - self.first_cycled_at < WATCHDOG_GRACE:
            return
        limit = WATCHDOG_TICKS * self.config.period
        heard = [(k, t) for k, t in enumerate(self.state_at) if k not in self.lost]
        newest = max((t for _, t in heard), default=0.0)
        for k, t in heard:
            if newest - t > limit and now - t > limit:
                self.lose(k, f"arm's states (none for {WATCHDOG_TICKS} periods)")
        supervisor = self.service.supervisor
        if (now - self.cycled_at > limit and all(now - t <= limit for _, t in heard) and not self.service.done
                and supervisor is not None and supervisor.stop_reason is None):
            # every arm talks, yet no tick is common to all: one arm's states lag the others' (a slow link)
            lag = self.state_lag()
            self.events.append(f"no tick every arm has for {WATCHDOG_TICKS} periods (states {lag} ticks apart) "
                               f"at cycle {self.cycles}")
            self.service.safe_stop(f"the arms' states are {lag} ticks apart: no tick to cycle on")

    def state_lag(self) -> int:
        """[ticks] between the newest states of the arms that are not lost."""
        newest = [max(self.pending[k]) if self.pending[k] else self.last_tick for k in range(len(self.arms))
                  if k not in self.lost]
        return max(newest) - min(newest) if newest else 0

    def report(self) -> dict:
        """service.json: the status, the task's counters, its events and the refusals."""
        c = self.service.distributor.counters
        sup = self.service.supervisor
        return {**self.status(), "cycles": self.cycles, "qp_solves": c.solves, "qp_failures": c.failures,
                "qp_fallbacks": c.fallbacks, "qp_fast": c.fast, "stop_reason": sup.stop_reason if sup else None,
                "events": self.events, "refused": self.refused()}

    def keep_record(self) -> None:
        """The loop's share of the record: rows waiting written once old, service.json rewritten once a second."""
        if self.record_file is not None:
            self.record_file.flush_if_due()
            if self.snapshot.due():
                self.snapshot.write(self.report())

    def close_record(self) -> None:
        """The last rows, the file's footer and the final service.json."""
        if self.record_file is not None:
            self.record_file.close()
            self.snapshot.write(self.report(), final=True)


def object_state_body(record: CycleRecord) -> np.ndarray:
    """The OBJECT_STATE body of a cycle: the object's pose (position, quaternion) and twist synthesized from the
    arms' states, W F_C from their sensors and the F_e estimate (world frame)."""
    pose = record.object_pose
    return np.concatenate((pose[:3, 3], quaternion_from_matrix(pose[:3, :3]), record.object_twist,
                           record.object_wrench, record.env_estimate))


def check_owner(session, cell: str, endpoints: Endpoints, timeout: float) -> None:
    """TransportError when the cell already has a live service (one owner per cell).

    A session is open before its links are, and a question asked before the link to the owner is up reaches
    nobody: counting links does not tell (peers learnt of by gossip count too: a second service can have all
    its links up, none of them to the owner, whose link comes later, and go on to drive the cell). So with
    named peers (`--connect`: the cell's processes, or a `tandem router`)
    the check asks who is there (transport.WHO) until each named endpoint is one that an answer lists among
    its listen endpoints, or up to PEERS_TIMEOUT; a service's answer, or its liveliness token, refuses at
    once. A named endpoint nobody answers for (a monitor, a locator spelt otherwise than its process listens
    on) costs the whole wait. With no named peers (found by scouting) it watches for the owner's token for
    `timeout` [s]: a service starts that much later.

    Not covered: two services starting within one check of each other (each answers WHO only once it owns
    the cell), and an owner reachable only through a peer not named, whose link may still be coming.
    """
    presence = Presence(session, cell)
    try:
        named = set(endpoints.connect) if endpoints.mode == "peer" else set()
        deadline = time.monotonic() + (max(timeout, PEERS_TIMEOUT) if named else timeout)
        heard: set[str] = set()  # the endpoints the answering processes listen on
        while not (owned := "service" in presence.alive) and time.monotonic() < deadline:
            if named:
                answers = query(session, query_key(cell, "**", WHO), timeout=ASK_TIMEOUT)
                if any(a.get("role") == "service" for a in answers):
                    owned = True
                    break
                heard.update(e for a in answers for e in a.get("listen", ()))
                if named <= heard:
                    owned = "service" in presence.alive
                    break
            time.sleep(0.01)
    finally:
        presence.undeclare()
    if owned:
        raise TransportError(f"cell {cell!r} already has a coordination service; one service drives a cell "
                             f"(stop it first, or serve another --cell)")


def main(config: ServeConfig) -> int:
    """Run the service until SIGTERM/SIGINT; 0 on a clean stop."""
    proc = ServiceProcess(config)
    freeze_startup_objects()
    inbox = Inbox()
    stop = stop_on_signals(inbox)
    cell = config.cell
    with open_session(config.endpoints) as session:
        check_owner(session, cell, config.endpoints, config.owner_timeout)
        who = declare_who(session, cell, "service", config.endpoints)
        subscribers = [session.declare_subscriber(key(cell, Kind.ARM_STATE, arm), inbox.samples(f"state:{k}"))
                       for k, arm in enumerate(proc.arms)]
        queryables = [session.declare_queryable(query_key(cell, "service", name), inbox.queries(f"query:{name}"))
                      for name in ("status", "config", "command")]
        setpoint_pubs = [session.declare_publisher(key(cell, Kind.ARM_SETPOINT, arm), express=True)
                         for arm in proc.arms]
        status_pub = session.declare_publisher(key(cell, Kind.STATUS))
        proc.object_publisher = session.declare_publisher(key(cell, Kind.OBJECT_STATE))
        roles = {f"robot/{arm}": k for k, arm in enumerate(proc.arms)}

        def on_presence(role: str, alive: bool) -> None:
            if alive and role.removesuffix("/held") in roles and role.endswith("/held"):
                inbox.put("held", roles[role.removesuffix("/held")])  # a robot in its safe hold says so
            elif alive and role.startswith("plant/held/") and f"robot/{role[11:]}" in roles:
                inbox.put("held", roles[f"robot/{role[11:]}"])  # the drives hold that arm
            elif not alive and role in (*roles, "plant"):
                inbox.put("lost", roles.get(role, role))

        presence = Presence(session, cell, on_change=on_presence)
        # (no wait for the setpoints' subscribers: a robot declares its own before it sends the state that a
        # setpoint answers, on the same link)
        token = session.liveliness().declare_token(alive_key(cell, "service"))
        next_status = time.monotonic()

        def publish_status() -> None:
            nonlocal next_status
            status_pub.put(proc.status_message())
            next_status = time.monotonic() + STATUS_INTERVAL

        try:
            while not stop.is_set():
                wait = min(0.2, next_status - time.monotonic(), HELD_GRACE if proc.held_since else 0.2)
                item = inbox.get(timeout=max(0.0, wait))
                while item is not None:  # everything waiting, then a cycle on each tick ready (real time: one)
                    tag, payload, sent = item
                    if tag.startswith("state:"):
                        proc.on_state(int(tag[6:]), payload, sent)
                    elif tag.startswith("query:"):
                        proc.answer(tag[6:], payload)
                    elif tag == "held":
                        proc.held(payload)
                        publish_status()
                    elif tag == "lost":
                        if payload == "plant":
                            proc.lose_plant()
                        else:
                            proc.lose(payload)
                        publish_status()
                    item = inbox.get(timeout=0.0)
                while proc.ready():  # pipelined: the next tick's states may have come during this tick's cycle
                    proc.cycle(setpoint_pubs)
                    phase = proc.service.phase
                    if proc.cycles % STATUS_EVERY == 0 or phase != proc._last_phase:
                        publish_status()
                        proc._last_phase = phase
                proc.watch(time.monotonic())
                proc.keep_record()
                if time.monotonic() >= next_status:  # also when nothing cycles: a status lost is sent again
                    publish_status()
        finally:
            proc.service.safe_stop("service stopped")
            token.undeclare()
            presence.undeclare()
            for entity in (*subscribers, *queryables, who, *setpoint_pubs, status_pub, proc.object_publisher):
                entity.undeclare()
            proc.close_record()  # last: every state taken is in it, counted
    return 0
