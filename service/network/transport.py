"""Zenoh for tandem's processes: session configuration, one inbox per process, presence and queries.

Every process runs one main thread. Subscribers and queryables hand what
they receive to the process's Inbox (from Zenoh's own thread, which only
enqueues); the main thread takes it out in arrival order and never closes a
session from a callback. A robot controller's frames and setpoints and the
real-time plant's torques are the exception (Inbox.handled): handled on the
Python thread Zenoh hands them to (never its network thread), under the
inbox's lock, which the main thread takes for its own turns. Presence is a liveliness token per process
under tandem/<cell>/alive/.
"""

from __future__ import annotations

import collections
import gc
import json
import os
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

# Zenoh's own runtime layout, not ZENOH_RUNTIME's folding of it into two threads: folded, a session joining a
# running cell deadlocked inside Zenoh (gdb: an app worker blocked in a low-latency gossip send holding the
# routing tables, the other workers and Session.get waiting on them), in the tests' process and in a second
# service; the few cycles a second the folding gains are not worth that.
import zenoh

from models.errors import ConfigError, TandemError
from service.wire.protocol import query_key

SEND_TIME = struct.Struct("<q")
"""Attachment of a stamped control message (send_stamp): the sender's CLOCK_MONOTONIC [ns], for per-hop latency on one
machine."""


class TransportError(TandemError):
    """A Zenoh session that cannot open, or a peer that did not appear in time."""


@dataclass(frozen=True)
class Endpoints:
    """Where a process listens and whom it connects to (Zenoh locators such as tcp/127.0.0.1:7447).

    multicast: Zenoh's multicast scouting, to find peers on the LAN without naming them;
    off, only the named endpoints are used (tests and the distributed run on loopback).
    mode: peer (peer-to-peer, no router needed) or client (through a router).
    lowlatency: Zenoh's low-latency unicast transport (no batching queue, QoS off): less latency a hop, so
    more cycles per second; every session on the link must set it alike.
    gossip: Zenoh's gossip scouting, by which a peer learns of others from the peers it has and links to them;
    off, a peer links only to whom it names and who names it.
    """

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast: bool = False
    mode: str = "peer"
    lowlatency: bool = False
    gossip: bool = True

    def links(self) -> int:
        """Links a session on these endpoints should come to have: a client one (its router or peer), a
        peer one per connect endpoint (0 when it only scouts)."""
        return 1 if self.mode == "client" else len(self.connect)


def zenoh_config(endpoints: Endpoints) -> zenoh.Config:
    """The Zenoh configuration for `endpoints`; ConfigError names a bad locator."""
    if endpoints.mode not in ("peer", "client", "router"):
        raise ConfigError(f"mode must be peer, client or router, got {endpoints.mode!r}")
    for field, values in (("listen", endpoints.listen), ("connect", endpoints.connect)):
        for v in values:
            proto, sep, address = v.partition("/")
            if not sep or proto not in ("tcp", "udp", "quic", "tls", "unixsock-stream", "ws") or not address:
                raise ConfigError(f"{field} endpoint {v!r} is not a Zenoh locator such as tcp/127.0.0.1:7447")
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(endpoints.mode))
    if endpoints.listen:
        config.insert_json5("listen/endpoints", json.dumps(list(endpoints.listen)))
    if endpoints.connect:
        config.insert_json5("connect/endpoints", json.dumps(list(endpoints.connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(endpoints.multicast))
    if not endpoints.gossip:
        config.insert_json5("scouting/gossip/enabled", "false")
    if endpoints.lowlatency:
        config.insert_json5("transport/unicast/lowlatency", "true")
        config.insert_json5("transport/unicast/qos/enabled", "false")
    return config


def open_session(endpoints: Endpoints) -> zenoh.Session:
    """An open Zenoh session (use it as a context manager so it closes on every path)."""
    config = zenoh_config(endpoints)
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        reason = str(err).split("  at ")[0].strip()  # Zenoh appends where in its Rust sources it failed
        where = []
        if endpoints.connect:
            where.append(f"connecting to {', '.join(endpoints.connect)}")
        if endpoints.listen:
            where.append(f"listening on {', '.join(endpoints.listen)}")
        raise TransportError(f"cannot open a Zenoh {endpoints.mode} session "
                             f"{' and '.join(where) or 'by scouting'}: {reason}") from err


class Inbox:
    """What a process receives, in arrival order: (tag, payload bytes, send time [ns] or None) or (tag, query).

    A deque and a lock that stands for "there may be something": queue.SimpleQueue is not used because in
    CPython 3.11 its get(timeout=...) can wait for the next put instead of its timeout, when the lock was
    already free and the deadline passes within the call (a real-time plant can stall in it for seconds);
    a threading.Lock's timed acquire checks its deadline. Many threads put, one (the process's main
    thread) gets.
    """

    def __init__(self):
        self._items: collections.deque = collections.deque()
        self._maybe = threading.Lock()  # free when an item may be waiting
        self._maybe.acquire()
        self.lock = threading.Lock()
        """Held by a `handled` subscriber's handler while it runs; the main thread takes it to touch the same state
        (a signal handler must never take it)."""
        self._closed = False
        self.error: Exception | None = None  # what a `handled` handler raised

    def _put(self, item: tuple) -> None:
        self._items.append(item)
        if self._maybe.locked():
            try:
                self._maybe.release()
            except RuntimeError:  # another thread freed it in between
                pass

    def samples(self, tag: str) -> zenoh.handlers.Callback:
        """A subscriber handler putting (tag, payload, send_ns) into the inbox, from Zenoh's thread."""
        put = self._put

        def on_sample(sample: zenoh.Sample) -> None:
            put((tag, sample.payload.to_bytes(), _send_ns(sample)))

        # indirect: Zenoh hands the sample to a Python thread of its own, so its network thread does not wait
        # for the GIL to run the callback (which slows the whole loop)
        return zenoh.handlers.Callback(on_sample, indirect=True)

    def handled(self, handler) -> zenoh.handlers.Callback:
        """A subscriber handler that runs handler(payload, send_ns) on the Python thread Zenoh gives this
        subscriber (one per subscriber; frames and setpoints then keep no common order, only the lock's), as
        soon as it holds `lock`, instead of waking the main thread for it: no hand-over between threads a
        message, so less CPU a cycle and fewer late answers (and more CPU left to the other processes on the
        machine). An Exception raised in it is handed to the main thread as ("error", exception, None) and
        kept in `error` (check() raises it), and no handler of this inbox runs after it or after close()."""
        lock, put = self.lock, self._put

        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                if self._closed:
                    return
                try:
                    handler(sample.payload.to_bytes(), _send_ns(sample))
                except Exception as err:  # noqa: BLE001 - the main thread raises it
                    self._closed, self.error = True, err
                    put(("error", err, None))

        return zenoh.handlers.Callback(on_sample, indirect=True)

    def close(self) -> None:
        """No `handled` handler runs from now on; one running now is waited for (the main thread is about to
        undeclare what they use)."""
        with self.lock:
            self._closed = True

    def check(self) -> None:
        """close(), then raise the error a handler stopped on, if one did (it may have come after the main
        thread's last get)."""
        self.close()
        if self.error is not None:
            raise self.error

    def queries(self, tag: str) -> zenoh.handlers.Callback:
        """A queryable handler putting (tag, query, None) into the inbox; the main thread replies."""
        put = self._put
        return zenoh.handlers.Callback(lambda query: put((tag, query, None)), indirect=False)

    def put(self, tag: str, item=None) -> None:
        """Wake the main thread with a message of our own (a signal, say)."""
        self._put((tag, item, None))

    def get(self, timeout: float | None) -> tuple | None:
        """The next item, or None after `timeout` [s] (None: wait as long as it takes)."""
        items = self._items
        if items:
            return items.popleft()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if deadline is None:
                self._maybe.acquire()
            else:
                left = deadline - time.monotonic()
                if left <= 0.0 or not self._maybe.acquire(timeout=left):
                    return items.popleft() if items else None
            if items:  # else the lock was freed for an item taken already: wait again
                return items.popleft()


def freeze_startup_objects() -> None:
    """Take every object made so far (the imports', the models', the compiled graphs') out of the garbage
    collector's later passes: a full collection over them all would take milliseconds, a stall of whichever
    loop it falls in; what the loop makes is collected as before."""
    gc.collect()
    gc.freeze()


def realtime_priority(priority: int | None) -> None:
    """Run this thread, and every thread it starts from now on (Zenoh's among them), under SCHED_FIFO at
    `priority` (1-99): the arm loops run before any ordinary process on the machine. None: as it is.

    Call it after the process's native code is built (a compiler would inherit it) and before its Zenoh
    session opens. ConfigError when the priority is out of range or the process may not raise it.
    """
    if priority is None:
        return
    if not 1 <= priority <= 99:
        raise ConfigError(f"rt_priority must be 1-99, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        raise ConfigError("--rt-priority needs Linux (SCHED_FIFO through sched_setscheduler)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as err:
        raise ConfigError(f"--rt-priority {priority} refused ({err.strerror}): it needs CAP_SYS_NICE (root, "
                          "setcap cap_sys_nice+ep on the interpreter, or an rtprio limit in "
                          "/etc/security/limits.conf) and, in a container, a real-time CPU budget "
                          "(docker run --cpu-rt-runtime=950000 --ulimit rtprio=99)") from err


def _send_ns(sample: zenoh.Sample) -> int | None:
    """The send time a sample's attachment carries (send_stamp), or None."""
    attachment = sample.attachment
    return SEND_TIME.unpack(attachment.to_bytes())[0] if attachment is not None else None


STAMP_EVERY = 8
"""Ticks between two stamped ticks: the control messages of ticks k with k % STAMP_EVERY == 0 carry their send
time (send_stamp), the others none. Per-hop latency is then a sample of one tick in 8; stamping every
message would cost the cell CPU every cycle and lower the rate it runs at. A real-time plant stamps every
sensor frame: a robot controller tells a frame too old to answer by its stamp."""


def send_stamp(tick: int, every: int = STAMP_EVERY) -> bytes | None:
    """The attachment of a control message of plant tick `tick`: now (CLOCK_MONOTONIC [ns]) on every
    `every`-th tick, else None (no attachment)."""
    return SEND_TIME.pack(time.monotonic_ns()) if tick % every == 0 else None


def alive_key(cell: str, role: str) -> str:
    """Liveliness key of a process: role is plant, service, or robot/<arm>."""
    return f"tandem/{cell}/alive/{role}"


class Presence:
    """Who is alive in a cell, kept current by a liveliness subscriber (with the tokens already there)."""

    def __init__(self, session: zenoh.Session, cell: str, on_change=None):
        self.cell = cell
        self.alive: set[str] = set()
        self._changed = threading.Condition()
        self._on_change = on_change
        prefix = f"tandem/{cell}/alive/"
        self._prefix = prefix

        def on_sample(sample: zenoh.Sample) -> None:
            role = str(sample.key_expr)[len(prefix):]
            with self._changed:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.alive.add(role)
                else:
                    self.alive.discard(role)
                self._changed.notify_all()
            if self._on_change is not None:
                self._on_change(role, sample.kind == zenoh.SampleKind.PUT)

        self.subscriber = session.liveliness().declare_subscriber(
            prefix + "**", zenoh.handlers.Callback(on_sample, indirect=False), history=True
        )

    def wait_for(self, roles: list[str], timeout: float, stop: threading.Event | None = None) -> None:
        """Return when every role is alive; TransportError naming the missing ones after `timeout` [s]."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                missing = [r for r in roles if r not in self.alive]
                if not missing or (stop is not None and stop.is_set()):
                    return
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise TransportError(f"cell {self.cell}: no sign of {', '.join(missing)} after {timeout:g} s")
                self._changed.wait(min(left, 0.1))

    def undeclare(self) -> None:
        self.subscriber.undeclare()


def wait_for_links(session: zenoh.Session, count: int, timeout: float) -> int:
    """Wait until the session has `count` peers or routers connected, at most `timeout` [s]; how many it has.

    A session is open before its links are: a query sent at once reaches only the peers already there. For a
    client (the operator verbs: one link, to a router or a peer) the count says it; a peer's count also takes
    peers learnt of by gossip, so it does not say which are linked (service.network.node.check_owner asks instead).
    """
    deadline = time.monotonic() + timeout
    while True:
        linked = linked_peers(session)
        if linked >= count or time.monotonic() > deadline:
            return linked
        time.sleep(0.01)


def linked_peers(session: zenoh.Session) -> int:
    """How many peers and routers the session has links to now."""
    info = session.info
    return len(info.peers_zid()) + len(info.routers_zid())


def alive_roles(session: zenoh.Session, cell: str, timeout: float = 1.0) -> list[str]:
    """The roles whose liveliness tokens this session sees in `cell` now (asked, not subscribed)."""
    prefix = f"tandem/{cell}/alive/"
    roles = []
    for reply in session.liveliness().get(prefix + "**", timeout=timeout):
        if reply.ok is not None:
            roles.append(str(reply.ok.key_expr)[len(prefix):])
    return sorted(set(roles))


def wait_for_queryable(session: zenoh.Session, key: str, timeout: float) -> bool:
    """Wait until a queryable on `key` is known to this session (matching status), at most `timeout` [s]."""
    querier = session.declare_querier(key, target=zenoh.QueryTarget.ALL)
    try:
        deadline = time.monotonic() + timeout
        while not querier.matching_status.matching:  # (a MatchingStatus is true as an object: see subscribed)
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True
    finally:
        querier.undeclare()


def query(session: zenoh.Session, key: str, payload: dict | None = None, timeout: float = 2.0,
          bounded: bool = False) -> list[dict]:
    """Ask every queryable on `key` (JSON in, JSON out); the answers, errors as {"error": message}.

    bounded: collect for `timeout` [s] and return, whether or not Zenoh has closed the query by then (a live
    display that must never stall on one refresh); otherwise wait for the query's end.
    """
    kwargs = {"timeout": timeout, "target": zenoh.QueryTarget.ALL}
    if payload is not None:
        kwargs["payload"] = json.dumps(payload)
    handler = session.get(key, **kwargs)
    if bounded:
        replies, end = [], time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                reply = handler.try_recv()
            except zenoh.ZError:  # the query is over: every reply is in
                break
            if reply is None:
                time.sleep(0.005)
            else:
                replies.append(reply)
    else:
        replies = list(handler)
    return [_answer(reply) for reply in replies]


def _answer(reply: zenoh.Reply) -> dict:
    """A reply as a dict: its JSON object, or {"error": message} for an error reply (tandem's JSON one, or
    Zenoh's plain text) and for a reply that is no JSON object (nothing of it is taken but a short quote)."""
    sample = reply.ok if reply.ok is not None else reply.err
    text = sample.payload.to_bytes().decode("utf-8", errors="replace")
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = None
    if reply.ok is not None:
        return value if isinstance(value, dict) else {"error": f"a reply that is not a JSON object: {text[:80]!r}"}
    if isinstance(value, dict) and isinstance(value.get("error"), str):
        return {"error": value["error"]}
    return {"error": text[:500]}


def reply_json(query: zenoh.Query, key: str, answer: dict | None = None, error: str | None = None) -> None:
    """Answer a query with JSON: the answer, or {"error": message} as an error reply; then release it (the reply
    is final)."""
    with query:
        if error is not None:
            query.reply_err(json.dumps({"error": error}))
        else:
            query.reply(key, json.dumps(answer))


WHO = "who"
"""The query a cell's processes answer at once, from Zenoh's thread: {"role": ..., "listen": [its listen
endpoints]}. The plant and the robot controllers answer from the moment their sessions are open, a service
once it owns the cell (service.network.node.check_owner), a `tandem router` in every cell: a starting service hears
its named peers by it."""


def declare_who(session: zenoh.Session, cell: str, role: str, endpoints: Endpoints):
    """The queryable answering WHO for this process (its answer is fixed: no state to share with the main
    thread, so it answers on Zenoh's thread, during startup too). cell "*": in every cell (a router)."""
    answer = {"role": role, "listen": list(endpoints.listen)}

    def reply(query: zenoh.Query) -> None:
        asked = str(query.key_expr).split("/")  # tandem/<cell>/...: the answer is the asking cell's
        if len(asked) > 1 and "*" not in asked[1]:
            reply_json(query, query_key(asked[1], role, WHO), answer)

    return session.declare_queryable(query_key(cell, role, WHO), zenoh.handlers.Callback(reply, indirect=False))


def stop_on_signals(inbox: Inbox) -> threading.Event:
    """SIGTERM and SIGINT set the returned event and wake the main thread (call from the main thread)."""
    import signal

    stop = threading.Event()

    def handler(signum, _frame):
        stop.set()
        inbox.put("signal", signum)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


class MemoryPublisher:
    """A publisher that keeps what is put on it: a node's stand-in for Zenoh when it runs in one process."""

    def __init__(self):
        self.sent: list[bytes] = []

    def put(self, payload: bytes, attachment=None) -> None:
        self.sent.append(payload)


def subscribed(publishers: list) -> bool:
    """Every publisher has a matching subscriber (a zenoh MatchingStatus is true as an object whatever it says:
    its `matching` is the answer)."""
    return all(p.matching_status.matching for p in publishers)


def wait_for_subscribers(publishers: list, timeout: float, stop: threading.Event) -> None:
    """Return when every publisher has a matching subscriber (or stop is set); TransportError naming the others
    after `timeout` [s]."""
    deadline = time.monotonic() + timeout
    while not stop.is_set():
        missing = [str(p.key_expr) for p in publishers if not subscribed([p])]
        if not missing:
            return
        if time.monotonic() > deadline:
            raise TransportError(f"nobody subscribes to {', '.join(missing)} after {timeout:g} s")
        time.sleep(0.005)


def run_router(endpoints: Endpoints) -> int:
    """A Zenoh router in this process until SIGTERM/SIGINT (for processes on several machines)."""
    inbox = Inbox()
    stop = stop_on_signals(inbox)
    with open_session(endpoints) as session:
        who = declare_who(session, "*", "router", endpoints)  # a service naming this router hears it at once
        while not stop.is_set():
            inbox.get(timeout=0.5)
        who.undeclare()
    return 0


class LoopMeter:
    """A process's loop from its first cycle to its last: cycles per second of wall time, CPU time per cycle
    (the whole process, and its main thread alone: the rest is Zenoh's threads).

    Both end at the last cycle, not when asked: a process reports at exit, after the cell's shutdown and its
    own record writing, which would count as loop time (and a short run would read a lower rate than it
    ran at). The CPU clocks, system calls, are read every SAMPLE_EVERY cycles.
    """

    SAMPLE_EVERY = 64

    def __init__(self, clock=time.monotonic, cpu_clock=None):
        """clock: the wall clock [s] read at each tick; cpu_clock: () -> (process CPU [s], main-thread CPU [s]).
        Both are the system's unless a test passes fakes."""
        self.cycles = 0
        self._clock = clock
        self._cpu = cpu_clock if cpu_clock is not None else self._system_cpu
        self._wall0 = self._last = None
        # the main thread's own clock, whichever thread ticks (a robot's handlers run on Zenoh's)
        self._main_clock = time.pthread_getcpuclockid(threading.main_thread().ident)
        self._sampled = None  # (cycles, process CPU, main-thread CPU) at the last sample

    def _system_cpu(self) -> tuple[float, float]:
        return time.process_time(), time.clock_gettime(self._main_clock)

    def tick(self) -> None:
        now = self._clock()
        if self._wall0 is None:
            self._wall0, self._cpu0 = now, self._cpu()
            return
        self.cycles += 1
        self._last = now
        if self.cycles % self.SAMPLE_EVERY == 0:
            self._sampled = (self.cycles, *self._cpu())

    def report(self) -> dict:
        if self._wall0 is None or self.cycles == 0:
            return {"cycles": 0, "cycles_per_s": 0.0, "cpu_us_per_cycle": 0.0, "wall_s": 0.0,
                    "main_thread_cpu_us_per_cycle": 0.0}
        wall = self._last - self._wall0
        cycles, cpu, main = self._sampled if self._sampled is not None else (self.cycles, *self._cpu())
        return {"cycles": self.cycles, "cycles_per_s": self.cycles / wall if wall > 0.0 else 0.0, "wall_s": wall,
                "cpu_us_per_cycle": (cpu - self._cpu0[0]) / cycles * 1e6,
                "main_thread_cpu_us_per_cycle": (main - self._cpu0[1]) / cycles * 1e6}


RECENT_SAMPLES = 1 << 18
"""Per-message samples a process keeps (latency, ages): about two minutes at two a tick, 1 kHz."""


def recent_samples() -> collections.deque:
    """A buffer of the newest RECENT_SAMPLES samples: a process that runs for hours keeps constant memory
    (a list grew some 100 MB an hour per process) and its status stays as cheap as after two minutes."""
    return collections.deque(maxlen=RECENT_SAMPLES)


def latency_stats(samples_us) -> dict:
    """Median, p99 and max [us] of latency samples (None when there are none)."""
    if not samples_us:
        return {"median": None, "p99": None, "max": None, "count": 0}
    a = np.asarray(samples_us)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "count": int(a.size)}
