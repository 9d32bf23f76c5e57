"""One robot controller as a process (`tandem robot ARM`): sensor frames in, arm state out, setpoints in,
torques out, over Zenoh.

lockstep: the torques of tick k answer the service's setpoint of tick k.
pipelined: the torques of tick k apply the setpoint of tick k - 1 (tick 0's its own), sent as soon as both
the frame and that setpoint are in.
realtime: every sensor frame is answered at once with torques from the newest
setpoint (the arm's own loop keeps the plant's 1 kHz whatever the service's
rate); how many ticks old that setpoint was is counted. A frame that waited
more than STALE_FRAME_TICKS periods before this process took it (it was
stopped, or starved) is dropped unanswered and counted: its tick is gone.

Safe hold: when no setpoint answers a state within `hold_after` [s] (real
time: also when the newest setpoint is STALE_SETPOINT_TICKS ticks old), or on
SIGTERM, the controller holds its grasp frame where it is with the last
commanded grasp wrench (so the box keeps its share of support), its claw's
push into the box kept at what its wrist sensor read as the hold began (the
squeeze's share of this arm), and stays so until it exits; it never waits
for the service to send torques.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clients.builders import build_robot
from clients.plant.brakes import stop_glide
from clients.robot.controller import READINGS_IN_FRAME
from clients.robot.native_frames import OUT_NONFINITE, REFUSED, SATURATED, NativeFrames
from models.cell import Cell, CellConfig
from models.so3 import exp as so3_exp
from models.so3 import matrix_from_quaternion, quaternion_from_matrix
from service.cooperation.clock import SETPOINT_LAG, Clock
from service.cooperation.task import TaskConfig
from service.network.transport import (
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
    subscribed,
)
from service.recording.snapshot import JsonSnapshot
from service.wire.admission import SequenceWindow, Stream
from service.wire.bounds import WireBounds
from service.wire.messages import (
    ARM_SETPOINT_WIRE,
    ARM_STATE_WIRE,
    SETPOINT_WIRE_WRENCH,
    ArmSetpoint,
    prepare_wire_codecs,
)
from service.wire.protocol import Decoder, Kind, ProtocolError, arm_body, encode_body, key, query_key, refusals

STATE_WIRE_QUATERNION = ARM_STATE_WIRE["pose"].start + 3 + np.arange(4)
STATE_WIRE_FORCE = ARM_STATE_WIRE["wrench"].start + np.arange(3)
SETPOINT_WIRE_FORCE = SETPOINT_WIRE_WRENCH.start + np.arange(3)
SETPOINT_POSITION = ARM_SETPOINT_WIRE["pose"].start + np.arange(3)
SETPOINT_QUATERNION = ARM_SETPOINT_WIRE["pose"].start + 3 + np.arange(4)
SETPOINT_TWIST, SETPOINT_ACCELERATION = ARM_SETPOINT_WIRE["twist"], ARM_SETPOINT_WIRE["acceleration"]
"""Where a state's grasp quaternion and force, and a setpoint's force, pose, twist and acceleration lie among
the body's floats."""

HOLD_FORCE_KI = 300.0
"""[1/s] integral gain of the hold's push loop while the other arm holds by its own loop too (the service gone:
two loops on one squeeze). Stable with 1.2 times HOLD_FORCE_KP or 1.6 times this; twice this oscillates
(tests/clients/runs/test_hold.py)."""
HOLD_FORCE_KI_ALONE = 500.0
"""[1/s] the same when this arm's loop is the squeeze's only one: the other arm's drives hold it stiffly (its
controller gone). Stable with 1.2 times HOLD_FORCE_KP and 1.6 times this."""
HOLD_FORCE_KP = 1.0
"""[-] proportional gain of the hold's push loop: the push's error added to the feedforward at once. The loop
goes unstable at 1.5 with both arms in their hold, at 3 alone."""
HOLD_FORCE_RANGE = 20.0
"""[N] at most this much push added or taken by the hold's loop."""

PUSH_SEEN_TIME = 0.1
"""[s] time constant of the low-pass of the claw's measured force before a hold: the push the hold keeps."""

STALE_SETPOINT_TICKS = 50
"""[ticks] real time: a frame whose newest setpoint is older than this starts the safe hold (the service is
stalled or gone). Clean real-time runs on two cores saw setpoints up to 19 ticks old."""
STALE_FRAME_TICKS = 5
"""[ticks] real time: a sensor frame sent longer ago than this many periods when its handler runs is dropped
(answering a backlog after a stall would keep the CPU from the other processes for each of its frames)."""

HOLD_ON_EXIT = 0.2
"""[s] a stopping controller keeps answering sensor frames with safe-hold torques before it exits."""


@dataclass
class RobotNodeConfig:
    """One robot controller process. hold_after [s]: setpoint silence that triggers the safe hold."""

    task: TaskConfig
    arm: str
    cell: str = "cell"
    endpoints: Endpoints = field(default_factory=Endpoints)
    hold_after: float = 1.0
    record: Path | None = None
    period: float = 0.001
    clock: Clock = Clock.LOCKSTEP
    rt_priority: int | None = None  # SCHED_FIFO priority of the process (realtime_priority), None: ordinary

    def __post_init__(self):
        self.clock = Clock(self.clock)  # a plain str names one too


def _taken(decoder: Decoder, code: int, sending: str) -> bool:
    """Whether the C path took a message (code 0), counting a refusal where the decoder and the sequence
    window would; a state or torque that is not a number raises, as encode_body does."""
    if code == 0:
        decoder.accepted += 1
        return True
    if code in REFUSED:
        decoder.refuse(REFUSED[code])
        return False
    if code == OUT_NONFINITE:  # the message was good: what the controller made of it is not
        decoder.accepted += 1
        raise ProtocolError(f"{sending}: every number must be finite")
    raise ProtocolError(f"the controller's compiled graph failed (code {code})")


def _setpoint_body(setpoint: np.ndarray | bytes) -> np.ndarray:
    """A kept setpoint's message body (RobotProcess.setpoint_form's inverse)."""
    if isinstance(setpoint, np.ndarray):
        return setpoint
    return Decoder(Kind.ARM_SETPOINT).decode(setpoint).body


class RobotProcess:
    """The controller and its bookkeeping between messages: what comes in as message bytes, what goes out too.

    native: the frames, setpoints and torques through the controller's C path (NativeFrames) where it
    builds, else (and with native False) through the Python codec and the compiled graphs: same bytes.
    """

    def __init__(self, config: RobotNodeConfig, native: bool = True):
        cell = Cell(CellConfig(grasp=config.task.grasp, wall=config.task.wall))
        names = [s.name for s in cell.specs]
        if config.arm not in names:
            raise ValueError(f"arm must be one of {', '.join(names)}, got {config.arm!r}")
        self.config = config
        self.index = names.index(config.arm)
        self.controller = build_robot(config.task, cell, self.index, config.period)
        bounds = WireBounds.for_cell(cell)
        self.sensors = Decoder(Kind.SENSOR_FRAME, arm=self.index, bounds=bounds)
        self.setpoints = Decoder(Kind.ARM_SETPOINT, arm=self.index, bounds=bounds)
        # frames: past the newest taken by a bounded jump (in real time, and the wall clock's ticks since);
        # setpoints answer the state this process sent: at most its frame's tick
        period = config.period if config.clock == Clock.REALTIME else None
        self.frames = Stream(self.sensors, SequenceWindow(period=period))
        self.setpoint_stream = Stream(self.setpoints)
        prepare_wire_codecs()  # before the cell can see this process: the first cycle must not wait for a compiler
        self.native = NativeFrames.build(self.controller, self.index, bounds) if native else None
        self.tick = -1  # of the last sensor frame
        self.time = 0.0
        self.answered = -1  # the tick of the last torques sent
        self.silent_since: float | None = None  # wall time since which a setpoint is awaited
        self.hold: ArmSetpoint | None = None
        self.hold_reason: str | None = None
        self.hold_tick: int | None = None  # the frame on which the hold began
        self.on_hold = None  # called (no arguments) when a message's handler starts the hold: the main loop wakes
        self.stale_frames = 0  # real time: frames dropped as too old to answer
        self._hold_ki = HOLD_FORCE_KI  # [1/s] the push loop's integral gain in this hold
        self._hold_setpoint = None  # the hold as _answer takes it (setpoint_form)
        self._force_seen: np.ndarray | None = None  # [N] the claw's measured force, low-passed (world axes)
        self._last_setpoint = None  # the last one answered with: its grasp wrench is the one a hold keeps
        self.late = 0
        self.commands = 0
        self.realtime = config.clock == Clock.REALTIME  # each frame answered at once with the newest setpoint
        self._stale_frame_ns = STALE_FRAME_TICKS * config.period * 1e9
        self.lag = SETPOINT_LAG.get(config.clock, 0)  # [ticks] the setpoint a frame's torques apply: tick - lag
        # (in setpoint_form) realtime: the newest; pipelined: the newest, for the next frame
        self.setpoint: np.ndarray | bytes | None = None
        self.setpoint_tick = -1
        self.setpoint_age = recent_samples()  # realtime: ticks between a setpoint and the frame it is applied to
        self.sensor_latency_us = recent_samples()  # plant -> this controller [us]
        self.setpoint_latency_us = recent_samples()  # service -> this controller [us]
        self.meter = LoopMeter()
        self.snapshot: JsonSnapshot | None = None  # robot-ARM.json, once there is a record folder
        self.peers = None  # the cell's Presence, once the process is on the network: status names who is gone

    def setpoint_form(self, body: np.ndarray) -> np.ndarray | bytes:
        """A setpoint's message body as this process keeps setpoints: the body itself, or (the C path) its
        whole message."""
        if self.native is None:
            return body
        return encode_body(Kind.ARM_SETPOINT, 0, 0.0, self.index, body)

    def on_sensors(self, payload: bytes, sent_ns: int | None) -> tuple[bytes | None, bytes | None]:
        """The arm state's message to publish and the torques' message to send at once (or None), or
        (None, None) if refused or another arm's."""
        arrived = time.monotonic_ns() if sent_ns is not None else 0  # the hop's end, before any work on it
        if self.realtime and sent_ns is not None and arrived - sent_ns > self._stale_frame_ns:
            self.stale_frames += 1
            return None, None
        native = self.native
        if native is None:
            msg = self.frames.read(payload)
            if msg is None:
                return None, None
            self.tick, self.time = msg.sequence, msg.sim_time
            state = encode_body(Kind.ARM_STATE, self.tick, self.time, self.index,
                                self.controller.state_body_from(msg.body[READINGS_IN_FRAME]))
        else:
            code = native.frame(payload, *self.frames.window.span())
            if code == 0 or code == OUT_NONFINITE:  # the frame taken (as the Python path takes it before encoding)
                self.tick, self.time = native.tick, native.time
                self.frames.window.take(self.tick)
            if not _taken(self.sensors, code, "ARM_STATE"):
                return None, None
            state = native.state_message
        if sent_ns is not None:
            self.sensor_latency_us.append((arrived - sent_ns) * 1e-3)
        if self.hold is not None:
            self._hold_squeeze(state)
            return state, self._answer(self._hold_setpoint)
        force = arm_body(state)[STATE_WIRE_FORCE]  # the claw's force on the box, low-passed: a hold's push
        if self._force_seen is None:
            self._force_seen = np.array(force)
        else:
            self._force_seen += (force - self._force_seen) * (self.config.period / PUSH_SEEN_TIME)
        if self.realtime and self.setpoint is not None:
            age = self.tick - self.setpoint_tick
            self.setpoint_age.append(age)
            if age > STALE_SETPOINT_TICKS:
                torques = self.start_hold(f"no setpoint for {STALE_SETPOINT_TICKS} ticks after tick "
                                          f"{self.setpoint_tick}")
                if self.on_hold is not None:
                    self.on_hold()
                return state, torques
            return state, self._answer(self.setpoint)
        if self.lag and self.setpoint is not None and self.setpoint_tick == self._due_tick():
            self.silent_since = None
            return state, self._answer(self.setpoint)
        if self.silent_since is None:
            self.silent_since = time.monotonic()
        return state, None

    def on_setpoint(self, payload: bytes, sent_ns: int | None) -> bytes | None:
        """The torques' message to send for a setpoint, or None (refused, holding, no frame yet, the frame
        answered, or, pipelined, kept for the next frame)."""
        arrived = time.monotonic_ns() if sent_ns is not None else 0
        native = self.native
        if native is None:
            msg = self.setpoint_stream.read(payload, own_tick=self.tick)
            if msg is None:
                return None
            sequence, setpoint = msg.sequence, msg.body  # read as it came: the command graph reads the body
        else:
            window = self.setpoint_stream.window
            if not _taken(self.setpoints, native.setpoint(payload, *window.span(own_tick=self.tick)), "ARM_SETPOINT"):
                return None
            sequence, setpoint = native.sequence, payload
            window.take(sequence)
        if self.hold is not None or self.tick < 0:
            return None
        if sent_ns is not None:
            self.setpoint_latency_us.append((arrived - sent_ns) * 1e-3)
        if sequence < self.tick - self.lag:
            self.late += 1  # real time: the setpoint of an older tick, applied to the newest state
        if self.realtime:
            self.setpoint, self.setpoint_tick = setpoint, sequence
            self.silent_since = time.monotonic()  # the safe hold counts from the newest setpoint
            return self._answer(setpoint) if self.answered < self.tick else None
        if self.lag:
            self.setpoint, self.setpoint_tick = setpoint, sequence
            if sequence != self._due_tick() or self.answered >= self.tick:
                return None  # for the next frame
        self.silent_since = None
        return self._answer(setpoint)

    def _due_tick(self) -> int:
        """The tick whose setpoint the current frame's torques apply (pipelined: the one before; tick 0: its own)."""
        return max(self.tick - self.lag, 0)

    def _answer(self, setpoint: np.ndarray | bytes) -> bytes:
        """The torques' message for the current frame from a setpoint (setpoint_form), eqs. (14)-(15)."""
        self.answered = self.tick
        self._last_setpoint = setpoint
        self.commands += 1
        self.meter.tick()
        native = self.native
        if native is None:
            return encode_body(Kind.TORQUE_COMMAND, self.tick, self.time, self.index,
                               self.controller.command_wire(setpoint))
        code = native.command(setpoint)
        if code == SATURATED:
            self.controller.saturated += 1
        elif code:
            raise ProtocolError("TORQUE_COMMAND: every number must be finite" if code == OUT_NONFINITE
                                else f"the command's compiled graph failed (code {code})")
        return native.torque_message

    def start_hold(self, reason: str, alone: bool = False) -> bytes | None:
        """Enter the safe hold: the grasp frame glides to rest from the last setpoint's pose, at its speed, as
        the drives stop an arm (stop_glide), keeping the last commanded grasp wrench and the claw's push; the
        torques' message for the current frame if it is unanswered. alone: the other arm is held by its drives,
        so this arm's push loop is the squeeze's only one (HOLD_FORCE_KI_ALONE); it may be said later, in the
        hold, and the loop's output does not jump."""
        if self.hold is not None and alone and self._hold_ki != HOLD_FORCE_KI_ALONE:
            self._hold_integral *= self._hold_ki / HOLD_FORCE_KI_ALONE  # the same output at the new gain
            self._hold_ki = HOLD_FORCE_KI_ALONE
        if self.hold is None:
            self._hold_ki = HOLD_FORCE_KI_ALONE if alone else HOLD_FORCE_KI
            arm = self.controller.model
            last = self._last_setpoint
            if last is None:  # no setpoint yet: from where the arm is
                start = ArmSetpoint(arm.pose.copy(), np.array(arm.twist), np.zeros(6), np.zeros(6))
            else:  # from the last setpoint's pose and twist: the push of the arm's impedance stays as it was
                start = ArmSetpoint.from_wire_body(np.array(_setpoint_body(last)))
            self._hold_from = (np.array(start.pose), np.array(start.twist), np.array(start.acceleration))
            hold = ArmSetpoint(np.array(start.pose), np.zeros(6), np.zeros(6), np.array(start.wrench))
            self.hold = hold._replace(wire=hold.wire_body())
            self._hold_ticks = 0
            wire = np.array(self.hold.wire)
            self._glide(wire)  # the first frame's, at the speed the last setpoint had
            self._hold_setpoint = self.setpoint_form(wire)
            self._hold_normal, self._hold_push, self._hold_integral = None, None, 0.0
            self.hold_reason, self.hold_tick = reason, self.tick
        self.silent_since = None
        if 0 <= self.tick and self.answered < self.tick:
            return self._answer(self._hold_setpoint)
        return None

    def _hold_squeeze(self, state: bytes) -> None:
        """In the hold: the grasp frame's glide to rest for this frame, and this claw's push along its grasp axis
        (into the box: the squeeze's share of this arm) kept at what its own wrist sensor read before the hold
        (low-passed over PUSH_SEEN_TIME): the wrench's feedforward moves by HOLD_FORCE_KP times the push's error
        and HOLD_FORCE_KI (or _ALONE) times its integral (within +-HOLD_FORCE_RANGE). Without it the squeeze
        drifts once the service's internal-force loop is gone: the arms' position loops alone do not keep it."""
        body = arm_body(state)
        if self._hold_normal is None:
            self._hold_normal = matrix_from_quaternion(body[STATE_WIRE_QUATERNION])[:, 2]
            seen = body[STATE_WIRE_FORCE] if self._force_seen is None else self._force_seen
            self._hold_push = float(seen @ self._hold_normal)
        push = float(body[STATE_WIRE_FORCE] @ self._hold_normal)
        limit = HOLD_FORCE_RANGE / self._hold_ki
        self._hold_integral = min(max(self._hold_integral + (self._hold_push - push) * self.config.period, -limit),
                                  limit)
        wire = np.array(self.hold.wire)
        self._glide(wire)
        wire[SETPOINT_WIRE_FORCE] += self._hold_normal * (self._hold_ki * self._hold_integral
                                                          + HOLD_FORCE_KP * (self._hold_push - push))
        self._hold_setpoint = self.setpoint_form(wire)

    def _glide(self, wire: np.ndarray) -> None:
        """The hold's pose, twist and acceleration this frame: from the pose and twist it began with, to rest
        as the drives stop an arm (clients/plant/brakes.py stop_glide), so two arms stopped alike keep the box."""
        pose, twist, accel = self._hold_from
        travel, speed, acceleration, travel_a, speed_a, acceleration_a = stop_glide(
            self._hold_ticks * self.config.period)
        self._hold_ticks += 1
        moved = twist * travel + accel * travel_a
        wire[SETPOINT_POSITION] = pose[:3, 3] + moved[:3]
        wire[SETPOINT_QUATERNION] = quaternion_from_matrix(so3_exp(moved[3:]) @ pose[:3, :3])
        wire[SETPOINT_TWIST] = twist * speed + accel * speed_a
        wire[SETPOINT_ACCELERATION] = twist * acceleration + accel * acceleration_a

    def peer_gone(self, role: str) -> bytes | None:
        """A peer's liveliness token went: the service or another arm's controller gone, the task cannot go
        on, and this arm holds its grasp at once (as the drives hold an arm whose controller is gone); the
        torques' message for the current frame, if any."""
        if role == "service" or (role.count("/") == 1 and role.startswith("robot/")
                                 and role != f"robot/{self.config.arm}"):
            return self.start_hold(f"the {role} process is gone (its liveliness token went)",
                                   alone=role != "service")
        return None

    def peer_held(self, role: str) -> bytes | None:
        """Another arm's controller declared its held token, or the plant's drives hold another arm: that arm
        follows no setpoint now, so neither does this one (two force loops on one squeeze, the service's through
        this arm and the held arm's own, would work against each other): it holds at once; the torques' message
        for the current frame, if any."""
        if role.startswith("plant/held/"):
            return self.start_hold(f"the plant's drives hold the {role.removeprefix('plant/held/')}", alone=True)
        return self.start_hold(f"the {role.removesuffix('/held')} controller is in its safe hold")

    def hold_due(self) -> bool:
        """The setpoints have been silent for hold_after (lockstep: since the unanswered state went out)."""
        return (self.hold is None and self.silent_since is not None
                and time.monotonic() - self.silent_since >= self.config.hold_after)

    def status(self) -> dict:
        return {
            "role": f"robot/{self.config.arm}", "pid": os.getpid(), "cpu_s": time.process_time(),
            "arm": self.config.arm, "tick": self.tick,
            "commands": self.commands, "late_setpoints": self.late, "safe_hold": self.hold is not None,
            "hold_reason": self.hold_reason, "hold_tick": self.hold_tick,
            "torque_saturated_cycles": self.controller.saturated, "stale_frames": self.stale_frames,
            "refused": refusals((self.sensors, self.setpoints)),
            "loop": self.meter.report(),
            "clock": self.config.clock,
            "peers_gone": [] if self.peers is None else
            [role for role in ("plant", "service") if role not in self.peers.alive],
            "setpoint_age_ticks": latency_stats(self.setpoint_age) if self.setpoint_age else None,
            "sensor_latency_us": latency_stats(self.sensor_latency_us),
            "setpoint_latency_us": latency_stats(self.setpoint_latency_us),
        }

    def keep_record(self, final: bool = False) -> None:
        """robot-ARM.json: the status, rewritten once a second and at exit (final)."""
        if self.config.record is None:
            return
        if self.snapshot is None:
            self.snapshot = JsonSnapshot(self.config.record / f"robot-{self.config.arm}.json")
        if final or self.snapshot.due():
            self.snapshot.write(self.status(), final=final)


def main(config: RobotNodeConfig) -> int:
    """Run one robot controller until SIGTERM/SIGINT (then a short safe hold); 0 on a clean stop."""
    proc = RobotProcess(config)
    freeze_startup_objects()
    realtime_priority(config.rt_priority)
    inbox = Inbox()
    stop = stop_on_signals(inbox)
    cell, arm = config.cell, config.arm
    with open_session(config.endpoints) as session:
        who = declare_who(session, cell, f"robot/{arm}", config.endpoints)
        state_pub = session.declare_publisher(key(cell, Kind.ARM_STATE, arm), express=True)
        torque_pub = session.declare_publisher(key(cell, Kind.TORQUE_COMMAND, arm), express=True)

        def send_torques(message: bytes) -> None:
            torque_pub.put(message, attachment=send_stamp(proc.tick))

        def on_sensors(payload: bytes, sent: int | None) -> None:
            state, torques = proc.on_sensors(payload, sent)
            if torques is not None:  # first: the plant's tick waits for them, the service does not
                send_torques(torques)
            if state is not None:
                state_pub.put(state, attachment=send_stamp(proc.tick))

        def on_setpoint(payload: bytes, sent: int | None) -> None:
            torques = proc.on_setpoint(payload, sent)
            if torques is not None:
                send_torques(torques)

        # frames and setpoints are answered on Zenoh's threads (Inbox.handled); the main thread keeps the clock
        # of the safe hold and answers status queries, under the same lock
        subscribers = [
            session.declare_subscriber(key(cell, Kind.SENSOR_FRAME, arm), inbox.handled(on_sensors)),
            session.declare_subscriber(key(cell, Kind.ARM_SETPOINT, arm), inbox.handled(on_setpoint)),
        ]
        status_query = session.declare_queryable(query_key(cell, f"robot/{arm}", "status"), inbox.queries("status"))
        def on_presence(role: str, alive: bool) -> None:
            held = ((role.endswith("/held") and role != f"robot/{arm}/held")
                    or (role.startswith("plant/held/") and role != f"plant/held/{arm}"))
            inbox.put("lost" if not alive else "held" if held else "alive", role)

        proc.peers = Presence(session, cell, on_change=on_presence)
        proc.on_hold = lambda: inbox.put("wake")  # the held token goes out now, not at the loop's next timeout
        # the token once the service and the plant subscribe (the plant starts ticking when it sees it): a
        # message put before its subscriber is known is lost, and a lost first state leaves a frame unanswered
        token = None
        held_token = None  # declared once in the safe hold: the service stops the task on seeing it
        exit_at = None
        try:
            while exit_at is None or time.monotonic() < exit_at:
                if token is None and subscribed([state_pub, torque_pub]):
                    token = session.liveliness().declare_token(alive_key(cell, f"robot/{arm}"))
                if proc.hold is not None and held_token is None and token is not None:
                    held_token = session.liveliness().declare_token(alive_key(cell, f"robot/{arm}/held"))
                with inbox.lock:
                    if stop.is_set() and exit_at is None:
                        exit_at = time.monotonic() + HOLD_ON_EXIT
                        torques = proc.start_hold("stopping")
                        if torques is not None:
                            send_torques(torques)
                    timeout = config.hold_after if proc.silent_since is None else max(
                        0.0, proc.silent_since + config.hold_after - time.monotonic())
                    if exit_at is not None:
                        timeout = min(timeout, max(0.0, exit_at - time.monotonic()))
                    if token is None:
                        timeout = min(timeout, 0.01)  # a look at the subscribers again soon
                item = inbox.get(timeout=min(timeout, 1.0))
                with inbox.lock:
                    proc.keep_record()
                    if proc.hold_due():
                        torques = proc.start_hold(f"no setpoint for {config.hold_after:g} s after tick {proc.tick}")
                        if torques is not None:
                            send_torques(torques)
                    if item is None:
                        continue
                    tag, payload, _ = item
                    if tag == "error":
                        raise payload
                    if tag in ("lost", "held"):
                        torques = proc.peer_gone(payload) if tag == "lost" else proc.peer_held(payload)
                        if torques is not None:
                            send_torques(torques)
                    if tag == "status":
                        reply_json(payload, query_key(cell, f"robot/{arm}", "status"), proc.status())
            inbox.check()
        finally:
            inbox.close()
            if held_token is not None:
                held_token.undeclare()
            if token is not None:
                token.undeclare()  # first: a real-time plant counts a live, silent arm late
            proc.peers.undeclare()
            for entity in (*subscribers, status_query, who, state_pub, torque_pub):
                entity.undeclare()
            proc.keep_record(final=True)  # last: a message that came is in it, counted
    return 0
