"""The bare Zenoh ring: the cell's four processes and message pattern with no computation, as a yardstick.

Per cycle, as in the real loop: the plant publishes one sensor frame per
arm; each robot answers with its arm state; the service, once it has every
state, publishes one setpoint per arm; each robot answers with torques; the
plant, once it has every arm's torques, starts the next cycle. Same keys
(under another cell), same sizes, the send-time attachment on the same ticks
(transport.send_stamp), the same Inbox and publishers (the robots
answering on Zenoh's thread, as the robot controllers do); payloads are
zeros, nothing is encoded, decoded or computed. With LAG 1 (the pipelined
clock's pattern) each robot answers frame k with torques once it has the
setpoint of tick k - 1 (tick 0: its own), torques first, as the robot
controllers do.

    python -m clients.bench.ring ROLE CELL CYCLES LAG OUT LISTEN CONNECT...
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from service.network.transport import Endpoints, Inbox, Presence, open_session, send_stamp, wait_for_subscribers
from service.wire.protocol import Kind, key, message_size

ARMS = ("sv3x", "up6")


def ring_process(role: str, cell: str, cycles: int, out: Path, endpoints: Endpoints, lag: int = 0) -> None:
    inbox = Inbox()
    payload = {kind: bytes(message_size(kind)) for kind in Kind}
    with open_session(endpoints) as session:
        if role == "plant":
            subs = [session.declare_subscriber(key(cell, Kind.TORQUE_COMMAND, a), inbox.samples("t")) for a in ARMS]
            pubs = [session.declare_publisher(key(cell, Kind.SENSOR_FRAME, a), express=True) for a in ARMS]
        elif role == "service":
            subs = [session.declare_subscriber(key(cell, Kind.ARM_STATE, a), inbox.samples("s")) for a in ARMS]
            pubs = [session.declare_publisher(key(cell, Kind.ARM_SETPOINT, a), express=True) for a in ARMS]
        else:  # answering on Zenoh's thread, as the robot controllers do (Inbox.handled)
            arm = role.split("/")[1]
            state = session.declare_publisher(key(cell, Kind.ARM_STATE, arm), express=True)
            torque = session.declare_publisher(key(cell, Kind.TORQUE_COMMAND, arm), express=True)
            pubs = [state, torque]
            heard = [time.monotonic() + 115.0]  # the plant may start last, on a loaded machine
            counts = {"frames": 0, "setpoints": 0, "answered": 0}  # under the inbox's lock (Inbox.handled)

            def answer_if_due():  # frame k (counted from 1) takes setpoint max(k - lag, 1)
                frames = counts["frames"]
                if counts["answered"] < frames and counts["setpoints"] >= max(frames - lag, 1):
                    counts["answered"] = frames
                    torque.put(payload[Kind.TORQUE_COMMAND], attachment=send_stamp(frames - 1))

            def on_frame(_payload, _sent):
                heard[0] = time.monotonic()
                counts["frames"] += 1
                answer_if_due()
                state.put(payload[Kind.ARM_STATE], attachment=send_stamp(counts["frames"] - 1))

            def on_setpoint(_payload, _sent):
                counts["setpoints"] += 1
                answer_if_due()

            subs = [session.declare_subscriber(key(cell, Kind.SENSOR_FRAME, arm), inbox.handled(on_frame)),
                    session.declare_subscriber(key(cell, Kind.ARM_SETPOINT, arm), inbox.handled(on_setpoint))]
        never = threading.Event()
        if role != "plant":  # the first answer must not go before its subscriber is known: the plant waits for this
            wait_for_subscribers(pubs, 60.0, never)
        token = session.liveliness().declare_token(f"tandem/{cell}/alive/{role}")
        presence = Presence(session, cell)
        try:
            if role == "plant":
                presence.wait_for(["service", *(f"robot/{a}" for a in ARMS)], 60.0, never)
                wait_for_subscribers(pubs, 60.0, never)
                start = time.perf_counter()
                for tick in range(cycles):
                    for p in pubs:
                        p.put(payload[Kind.SENSOR_FRAME], attachment=send_stamp(tick))
                    for _ in ARMS:
                        inbox.get(timeout=10.0)
                wall = time.perf_counter() - start
                out.write_text(json.dumps({"cycles": cycles, "wall_s": wall, "cycles_per_s": cycles / wall}))
                return
            if role != "service":
                while time.monotonic() - heard[0] < 5.0:  # the plant is done when the frames stop
                    item = inbox.get(timeout=0.5)
                    if item is not None and item[0] == "error":
                        raise item[1]
                return
            first, tick = True, 0
            while True:
                item = inbox.get(timeout=120.0 if first else 5.0)  # the plant may start last, on a loaded machine
                first = False
                if item is None:
                    return  # the plant is done
                second = inbox.get(timeout=5.0)
                if second is None:
                    return
                for p in pubs:
                    p.put(payload[Kind.ARM_SETPOINT], attachment=send_stamp(tick))
                tick += 1
        finally:
            inbox.close()
            token.undeclare()
            presence.undeclare()
            for entity in (*subs, *pubs):
                entity.undeclare()


if __name__ == "__main__":
    role, cell, cycles, lag, out, listen, *connect = sys.argv[1:]
    ring_process(role, cell, int(cycles), Path(out),
                 Endpoints(listen=(listen,), connect=tuple(connect), lowlatency=True),  # as the cell's processes
                 lag=int(lag))
