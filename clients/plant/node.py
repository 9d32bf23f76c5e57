"""The simulated cell as a process (`tandem plant`): sensor frames out, torque commands in, over Zenoh.

lockstep and pipelined (the same here; they differ in which setpoint the
robots' torques apply): the plant is the clock. It publishes tick k's sensor frames and
steps when every arm's torques for tick k have arrived, or when `deadline`
[s] of wall time has passed (a miss, counted per arm; that arm's last
torques are applied).
realtime: the plant steps on the wall clock every period with the newest
torques it has; an arm whose torques for the previous tick had not arrived
by then is counted late (while its controller is alive).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from clients.builders import plant_config_for
from clients.plant.brakes import BRAKE_AFTER_TICKS, Brakes
from clients.plant.plant import Plant
from service.cooperation.clock import Clock
from service.cooperation.task import TaskConfig
from service.network.transport import (
    STAMP_EVERY,
    Endpoints,
    Inbox,
    LoopMeter,
    Presence,
    alive_key,
    declare_who,
    freeze_startup_objects,
    latency_stats,
    open_session,
    realtime_priority,
    recent_samples,
    reply_json,
    send_stamp,
    stop_on_signals,
    wait_for_subscribers,
)
from service.recording.row_file import RowFile
from service.recording.snapshot import JsonSnapshot
from service.wire.admission import BEHIND_TICKS, Stream
from service.wire.bounds import WireBounds
from service.wire.protocol import Decoder, Kind, encode_body, key, message_floats, query_key, refusals


@dataclass
class PlantNodeConfig:
    """The plant process. startup_timeout [s]: how long to wait for the robot controllers and the service."""

    task: TaskConfig
    cell: str = "cell"
    endpoints: Endpoints = field(default_factory=Endpoints)
    clock: Clock = Clock.LOCKSTEP
    noise: bool = True
    mismatch: bool = True
    seed: int = 0
    deadline: float = 2.0
    startup_timeout: float = 60.0
    record: Path | None = None
    max_seconds: float = 600.0
    rt_priority: int | None = None  # SCHED_FIFO priority of the process (realtime_priority), None: ordinary

    def __post_init__(self):
        self.clock = Clock(self.clock)  # a plain str names one too


class PlantProcess:
    """The plant and its bookkeeping: the torques received per tick, misses, lateness, the record."""

    def __init__(self, config: PlantNodeConfig):
        self.config = config
        self.plant = Plant(plant_config_for(config.task, noise=config.noise, mismatch=config.mismatch,
                                            seed=config.seed))
        self.arms = [s.name for s in self.plant.cell.specs]
        bounds = WireBounds.for_cell(self.plant.cell)
        # torques answer the frame this process published: at most its tick; in real time up to BEHIND_TICKS
        # late, on the other clocks not at all (the plant has stepped on without them)
        self.streams = [Stream(Decoder(Kind.TORQUE_COMMAND, arm=k, bounds=bounds)) for k in range(len(self.arms))]
        self.behind = BEHIND_TICKS if config.clock == Clock.REALTIME else 0
        # real time: every frame stamped, for the robots drop every frame that waited too long, not one in 8
        self.stamp_every = 1 if config.clock == Clock.REALTIME else STAMP_EVERY
        n, dof = self.plant.n_arms, self.plant.dof
        self.torques = np.zeros((n, dof))  # the newest received, per arm
        self.torque_tick = [-1] * n  # the tick each of those answered (a list: read twice a message)
        self.misses = np.zeros(n, dtype=int)
        self.brakes = Brakes(self.plant)  # the drives' hold of an arm whose controller is gone or silent
        self.silent = [0] * n  # ticks in a row each arm's torques were missing
        self.late = np.zeros(n, dtype=int)
        self.overruns = 0  # realtime: ticks the plant itself started late
        self.latency_us = recent_samples()  # torque message latency (send to receive)
        self.cycle_us = recent_samples()  # realtime: wall time from publishing tick k to its last torques [us]
        self.on_brake = None  # called with an arm's name when its drives take it (the token that says so)
        self.frame = self.plant.reset()
        self.record_file: RowFile | None = None  # a row a tick: the true state when its frame went out, the torques
        self.snapshot: JsonSnapshot | None = None  # plant.json, rewritten every second
        if config.record is not None:
            config.record.mkdir(parents=True, exist_ok=True)
            columns = [("tick", ()), ("truth_state", (len(self.plant.truth_state_row()),)), ("torques", (n, dof))]
            self.record_file = RowFile(config.record / "plant.mcap", columns, name="plant")
            self.snapshot = JsonSnapshot(config.record / "plant.json")
        self.meter = LoopMeter()
        self._frame_bodies = np.zeros((len(self.arms), message_floats(Kind.SENSOR_FRAME)))
        self._truth = self.plant.truth_state_row()  # the true state when the current frame went out (record)
        # whole ticks: simulated time summed in floats would give one tick too many or too few
        self.max_ticks = int(round(config.max_seconds / self.plant.config.control_period))

    def publish_frame(self, publishers: list) -> None:
        f = self.frame
        bodies = self._frame_bodies  # each arm's: its row of readings (q, dq, wrench_sensor), the contact force
        bodies[:, :-1] = f.readings
        bodies[:, -1] = f.contact_force
        stamp = send_stamp(f.tick, self.stamp_every)
        for k, pub in enumerate(publishers):
            pub.put(encode_body(Kind.SENSOR_FRAME, f.tick, f.time, k, bodies[k]), attachment=stamp)
        if self.config.record is not None:  # the true state now, while the arms compute (off the loop's path)
            self._truth = self.plant.truth_state_row()

    def on_torques(self, arm: int, payload: bytes, sent_ns: int | None) -> None:
        """Take arm `arm`'s torques (from its key) if they are valid, of that arm, and answer a frame not
        answered yet: refused and counted otherwise."""
        msg = self.streams[arm].read(payload, own_tick=self.frame.tick, behind=self.behind)
        if msg is None:
            return
        if sent_ns is not None:
            self.latency_us.append((time.monotonic_ns() - sent_ns) * 1e-3)
        self.torques[arm] = msg.body  # the six torques [N m]
        self.torque_tick[arm] = msg.sequence

    def complete(self) -> bool:
        """Every arm's torques for the current tick are in (an arm the drives hold sends none)."""
        if self.brakes.engaged:
            return all(t >= self.frame.tick for k, t in enumerate(self.torque_tick) if k not in self.brakes.engaged)
        return min(self.torque_tick) >= self.frame.tick  # (min, not np.all: cheaper for a few arms)

    def unanswered(self) -> np.ndarray:
        """Which arms have not sent torques for the current tick (a mask; never one the drives hold)."""
        mask = np.array(self.torque_tick) < self.frame.tick
        mask[list(self.brakes.engaged)] = False
        return mask

    def lose(self, role: str) -> None:
        """A robot controller's liveliness token went: the drives hold its arm from this tick on."""
        arm = role.removeprefix("robot/")
        if arm in self.arms:
            k = self.arms.index(arm)
            self.brakes.engage(k, "its controller's liveliness token went", self.torques[k])
            self._say_held(k)

    def _say_held(self, arm: int) -> None:
        if self.on_brake is not None:
            self.on_brake(self.arms[arm])

    def step(self) -> None:
        """Hold the arms whose torques stopped, record the row of this tick (true state, torques applied) and step
        one period."""
        tick, brakes = self.frame.tick, self.brakes
        for k, answered in enumerate(self.torque_tick):
            self.silent[k] = 0 if answered >= tick else self.silent[k] + 1
            if self.silent[k] >= BRAKE_AFTER_TICKS and k not in brakes.engaged:
                brakes.engage(k, f"no torques for {BRAKE_AFTER_TICKS} ticks", self.torques[k])
                self._say_held(k)
        for k in brakes.engaged:
            self.torques[k] = brakes.torques(k)
        if self.record_file is not None:  # the state taken when this tick's frame went out, and its torques
            self.record_file.append(self.frame.tick, self._truth, self.torques)
            if self.snapshot.due():
                self.snapshot.write(self.status())
        self.meter.tick()
        self.frame = self.plant.step(self.torques)

    def status(self) -> dict:
        return {
            "role": "plant", "pid": os.getpid(), "cpu_s": time.process_time(), "clock": self.config.clock,
            "tick": int(self.frame.tick),
            "sim_time_s": self.frame.time, "loop": self.meter.report(),
            "misses": dict(zip(self.arms, self.misses.tolist())), "late": dict(zip(self.arms, self.late.tolist())),
            "late_share": dict(zip(self.arms, (self.late / max(1, self.frame.tick)).tolist())),
            "overruns": self.overruns, "braked": self.brakes.report(self.arms),
            "torques_tick": dict(zip(self.arms, self.torque_tick)),
            "refused": refusals(s.decoder for s in self.streams),
            "torque_latency_us": latency_stats(self.latency_us),
            "loop_latency_us": latency_stats(self.cycle_us),
        }

    def close_record(self) -> None:
        """The last rows, the file's footer and the final plant.json."""
        if self.record_file is not None:
            self.record_file.close()
            self.snapshot.write(self.status(), final=True)


def main(config: PlantNodeConfig) -> int:
    """Run the plant until SIGTERM/SIGINT or max_seconds of simulated time; 0 on a clean stop."""
    proc = PlantProcess(config)
    freeze_startup_objects()
    realtime_priority(config.rt_priority)
    if config.clock == Clock.REALTIME and config.rt_priority is None:
        print("real time without --rt-priority: ordinary scheduling may make ticks late (counted in status: late, "
              f"overruns); an arm whose torques miss {BRAKE_AFTER_TICKS} ticks in a row is held by its drives",
              flush=True)
    inbox = Inbox()
    stop = stop_on_signals(inbox)
    cell = config.cell
    with open_session(config.endpoints) as session:
        who = declare_who(session, cell, "plant", config.endpoints)
        sensor_pubs = [session.declare_publisher(key(cell, Kind.SENSOR_FRAME, arm), express=True)
                       for arm in proc.arms]
        clock = _RealtimeClock(proc) if config.clock == Clock.REALTIME else None
        # lockstep: torques through the inbox (stepping on Zenoh's thread instead ran fewer cycles a second);
        # real time: taken on Zenoh's thread (Inbox.handled), the main thread keeping the clock
        # (and answering status)
        subscribers = [session.declare_subscriber(key(cell, Kind.TORQUE_COMMAND, arm),
                                                  inbox.samples(TORQUE_TAGS[k]) if clock is None
                                                  else inbox.handled(partial(clock.on_torques, k)))
                       for k, arm in enumerate(proc.arms)]
        status_query = session.declare_queryable(query_key(cell, "plant", "status"), inbox.queries("status"))
        presence = Presence(session, cell, on_change=lambda role, alive: (
            None if alive or not role.startswith("robot/") else inbox.put("lost", role)))
        token = session.liveliness().declare_token(alive_key(cell, "plant"))
        held_tokens = []  # plant/held/ARM: the drives hold that arm, so the others hold too and the task stops
        proc.on_brake = lambda arm: held_tokens.append(
            session.liveliness().declare_token(alive_key(cell, f"plant/held/{arm}")))
        try:
            presence.wait_for(["service", *(f"robot/{a}" for a in proc.arms)], config.startup_timeout, stop)
            wait_for_subscribers(sensor_pubs, config.startup_timeout, stop)
            period = proc.plant.config.control_period
            if clock is None:
                _lockstep(proc, inbox, stop, sensor_pubs, cell)
            else:
                _realtime(proc, inbox, stop, sensor_pubs, cell, period, presence, clock)
            inbox.check()
        finally:
            inbox.close()
            for held in held_tokens:
                held.undeclare()
            token.undeclare()
            presence.undeclare()
            for entity in (*subscribers, status_query, who, *sensor_pubs):
                entity.undeclare()
            proc.close_record()  # last: a message that came is in it, counted
    return 0


TORQUE_TAGS = tuple(f"torques:{k}" for k in range(16))
"""The inbox's tag of arm k's torques."""
TORQUE_ARMS = {tag: k for k, tag in enumerate(TORQUE_TAGS)}


def _handle(proc: PlantProcess, item, cell: str) -> None:
    """An item for the main thread (in real time under the inbox's lock): torques (lockstep), a status
    query, or a handler's error."""
    tag, payload, sent = item
    arm = TORQUE_ARMS.get(tag)
    if arm is not None:
        proc.on_torques(arm, payload, sent)
    elif tag == "status":
        reply_json(payload, query_key(cell, "plant", "status"), proc.status())
    elif tag == "lost":
        proc.lose(payload)
    elif tag == "error":
        raise payload


class _RealtimeClock:
    """Real time: torques are kept as they come; the main thread steps on the wall clock."""

    def __init__(self, proc: PlantProcess):
        self.proc = proc
        self.published_at = 0.0
        self.answered = True  # the current tick's torques are all in and timed, or not to be timed (startup)

    def on_torques(self, arm: int, payload: bytes, sent: int | None) -> None:
        proc = self.proc
        proc.on_torques(arm, payload, sent)
        if not self.answered and proc.complete():
            proc.cycle_us.append((time.monotonic() - self.published_at) * 1e6)
            self.answered = True


def _lockstep(proc: PlantProcess, inbox: Inbox, stop, publishers: list, cell: str) -> None:
    deadline_s = proc.config.deadline
    period = proc.plant.config.control_period
    while not stop.is_set() and proc.frame.tick < proc.max_ticks:
        if len(proc.brakes.engaged) == proc.plant.n_arms:  # no controller left to wait for: the wall clock paces
            item = inbox.get(timeout=period)
            if item is not None:
                _handle(proc, item, cell)
        proc.publish_frame(publishers)
        deadline = time.monotonic() + deadline_s
        while not proc.complete() and not stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0.0:
                proc.misses[proc.unanswered()] += 1
                break
            item = inbox.get(timeout=left)
            if item is not None:
                _handle(proc, item, cell)
        if stop.is_set():
            return
        proc.step()


def _realtime(proc: PlantProcess, inbox: Inbox, stop, publishers: list, cell: str, period: float,
              presence: Presence, clock: _RealtimeClock) -> None:
    # the first tick in lockstep: the wall clock starts once every arm has answered once
    proc.publish_frame(publishers)  # the frame and the plant are the main thread's: no lock
    deadline = time.monotonic() + proc.config.startup_timeout
    while not stop.is_set() and time.monotonic() < deadline:
        with inbox.lock:
            if proc.complete():
                break
        item = inbox.get(timeout=0.05)
        if item is not None:
            with inbox.lock:
                _handle(proc, item, cell)
    if stop.is_set():
        return
    with inbox.lock:
        proc.step()
    roles = [f"robot/{a}" for a in proc.arms]
    next_tick = time.monotonic()
    while not stop.is_set() and proc.frame.tick < proc.max_ticks:
        with inbox.lock:
            clock.published_at = time.monotonic()
            clock.answered = False
        proc.publish_frame(publishers)  # the frame and the plant are the main thread's: no lock
        next_tick += period
        while (left := next_tick - time.monotonic()) > 0.0:
            item = inbox.get(timeout=left)
            if item is not None:
                with inbox.lock:
                    _handle(proc, item, cell)
        with inbox.lock:
            if not proc.complete():
                # an arm whose controller has gone (a stopping cell) is not late: nothing of it is on its way
                alive = np.array([role in presence.alive for role in roles])
                proc.late[proc.unanswered() & alive] += 1
            proc.step()
        if time.monotonic() > next_tick + period:  # the plant itself fell a whole period behind: do not burst
            proc.overruns += 1
            next_tick = time.monotonic()
