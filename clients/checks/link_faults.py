"""A user-space TCP forwarder that injects link faults (delay, TCP-like loss, stall, cut) between two of the
cell's processes, for fault tests on a kernel with no netem.
"""

from __future__ import annotations

import errno
import os
import random
import select
import socket
import struct
import threading
import time
from collections import deque

TO_TARGET = "to_target"
"""The direction from the side that connected to the forwarder to the forwarder's target."""
TO_CLIENT = "to_client"
"""The direction from the target back to the side that connected."""
DIRECTIONS = (TO_TARGET, TO_CLIENT)

CHUNK = 65536
"""[bytes] read at most per recv: one chunk."""
JOIN_WITHIN = 1.0
"""[s] close() waits at most that long for the forwarder's threads."""
STALL_WAIT = 0.2
"""[s] stall() waits at most that long for a write begun before it to end."""
_POLL_MS = 100
"""[ms] a blocked write re-checks whether its connection was cut."""
_RESET = struct.pack("ii", 1, 0)  # SO_LINGER on, 0 s: close() sends a RST, not a FIN


def _directions(direction: str | None) -> tuple[str, ...]:
    if direction is None:
        return DIRECTIONS
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be {TO_TARGET!r}, {TO_CLIENT!r} or None (both), got {direction!r}")
    return (direction,)


class _Pipe:
    """One direction of one connection: reads `src`, queues (release time, chunk), writes `dst`.

    The reader writes a chunk itself when nothing is queued nor being written and the chunk is due now (no
    delay, no loss, no stall): no hand-over between threads. Otherwise the chunk is queued and the pipe's
    sender thread writes it when due, in order, every chunk due by then in one write.
    """

    def __init__(self, forwarder: Forwarder, connection: _Connection, direction: str, rng: random.Random):
        self.forwarder, self.connection, self.direction, self.rng = forwarder, connection, direction, rng
        self.src: socket.socket | None = None
        self.dst: socket.socket | None = None
        self.lock = threading.Lock()
        self.ready = threading.Condition(self.lock)  # for the sender: something queued, or a fault changed
        self.room = threading.Condition(self.lock)  # for the reader: the queue has room again
        self.queue: deque = deque()  # (release time [s, monotonic], chunk or None for the end of the stream)
        self.queued_bytes = 0
        self.writing = False  # a thread is writing to dst now (a chunk behind it must wait)
        self.bytes = self.chunks = self.lost = self.read_bytes = 0

    def stalled(self) -> bool:
        return self.forwarder._stalled[self.direction]

    # the reader

    def read_loop(self) -> None:
        fwd, conn, src, dst, lock = self.forwarder, self.connection, self.src, self.dst, self.lock
        stalled, direction, recv, dontwait = fwd._stalled, self.direction, src.recv, socket.MSG_DONTWAIT
        while not conn.aborted:
            try:
                data = recv(CHUNK)
            except OSError:
                conn.abort()
                return
            if conn.aborted:
                return
            if not data:
                self._enqueue(None, time.monotonic())
                return
            n = len(data)
            with lock:
                self.read_bytes += n
                delay = fwd._delay_s
                if fwd._loss > 0.0 and self.rng.random() < fwd._loss:
                    delay += fwd._retransmit_s
                    self.lost += 1
                direct = delay <= 0.0 and not self.queue and not self.writing and not stalled[direction]
                if direct:
                    # counted before the write: after it, this thread has only to let go of `writing` and read
                    self.writing = True
                    self.bytes += n
                    self.chunks += 1
                else:
                    limit = fwd.max_queue_bytes
                    while limit is not None and self.queued_bytes >= limit and not conn.aborted:
                        self.room.wait(_POLL_MS / 1000)
                    self.queue.append((time.monotonic() + delay, data))
                    self.queued_bytes += n
                    self.ready.notify()
            if direct:
                # no lock: while this thread writes nothing is queued (it alone queues) and the sender, finding
                # the queue empty, waits and touches nothing
                try:
                    try:
                        sent = dst.send(data, dontwait)
                    except BlockingIOError:
                        sent = 0
                    if sent != n:
                        self._write(data, sent)
                except OSError:
                    conn.abort()
                    return
                self.writing = False

    def _enqueue(self, data: bytes | None, now: float) -> None:
        with self.lock:
            self.queue.append((now + self.forwarder.delay_s, data))
            self.ready.notify()

    # the sender

    def send_loop(self) -> None:
        conn = self.connection
        while True:
            with self.lock:
                while True:
                    if conn.aborted:
                        return
                    if self.queue and not self.writing and not self.stalled():
                        wait = self.queue[0][0] - time.monotonic()
                        if wait <= 0.0:
                            break
                        self.ready.wait(wait)
                    else:
                        self.ready.wait()
                chunks, end, now = [], False, time.monotonic()
                while self.queue and self.queue[0][0] <= now:
                    data = self.queue.popleft()[1]
                    if data is None:
                        end = True
                        break
                    chunks.append(data)
                taken = sum(map(len, chunks))
                self.queued_bytes -= taken
                self.writing = True
                self.room.notify()
            try:
                if chunks:
                    self._write(chunks[0] if len(chunks) == 1 else b"".join(chunks))
                if end:
                    self.dst.shutdown(socket.SHUT_WR)  # the source's end of stream, passed on in order
            except OSError:
                conn.abort()
                return
            with self.lock:
                self.writing = False
                self.bytes += taken
                self.chunks += len(chunks)
            if end:
                return

    def _write(self, data: bytes, sent: int = 0) -> None:
        """`data` to dst from byte `sent` on; a write that cannot go on (the peer reads nothing) re-checks for a
        cut every _POLL_MS."""
        dst, dontwait = self.dst, socket.MSG_DONTWAIT
        if sent == 0:
            try:
                sent = dst.send(data, dontwait)
            except BlockingIOError:
                pass
            if sent == len(data):
                return
        view, poller = memoryview(data)[sent:], None
        while view:
            try:
                view = view[dst.send(view, dontwait) :]
            except BlockingIOError:
                if self.connection.aborted:
                    raise ConnectionAbortedError("the connection was cut") from None
                if poller is None:
                    poller = select.poll()
                    poller.register(dst, select.POLLOUT)
                poller.poll(_POLL_MS)

    def wake(self) -> None:
        with self.lock:
            self.ready.notify_all()
            self.room.notify_all()


class _Connection:
    """One accepted connection, its connection to the target and the four threads between them."""

    def __init__(self, forwarder: Forwarder, index: int, client: socket.socket):
        self.forwarder, self.index, self.client = forwarder, index, client
        self.target: socket.socket | None = None
        self.aborted = False
        self.closed = False
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.running = 0
        seed = forwarder.seed
        self.pipes = {
            d: _Pipe(forwarder, self, d, random.Random(f"{seed}/{index}/{d}") if seed is not None else random.Random())
            for d in DIRECTIONS
        }

    def start(self) -> None:
        self._spawn(self._run, "read-client")

    def _spawn(self, target, what: str) -> None:
        with self.lock:
            self.running += 1
        thread = threading.Thread(
            target=self._guarded,
            args=(target,),
            daemon=True,
            name=f"link-faults-{self.forwarder.port}-{self.index}-{what}",
        )
        self.forwarder._track(thread)
        thread.start()

    def _guarded(self, target) -> None:
        try:
            target()
        finally:
            with self.lock:
                self.running -= 1
                last = self.running == 0
            if last:
                self._close()

    def _run(self) -> None:
        """Connect to the target, start the other three threads and read the client."""
        fwd = self.forwarder
        try:
            target = self._connect()
        except OSError:
            with fwd._lock:
                fwd._target_failures += 1
            self.abort()
            return
        with self.lock:
            if self.aborted:  # cut or closed while connecting
                target.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _RESET)
                target.close()
                return
            self.target = target
        up, down = self.pipes[TO_TARGET], self.pipes[TO_CLIENT]
        up.src, up.dst, down.src, down.dst = self.client, target, target, self.client
        self._spawn(up.send_loop, "send-to-target")
        self._spawn(down.read_loop, "read-target")
        self._spawn(down.send_loop, "send-to-client")
        with fwd._lock:
            fwd._linked += 1
            fwd._changed.notify_all()
        up.read_loop()

    def _connect(self) -> socket.socket:
        """A connection to the target (TCP_NODELAY), given up on when the connection is cut meanwhile (a close()
        never waits for a slow target) or after connect_timeout [s]; OSError if none."""
        fwd = self.forwarder
        family, kind, proto, _, address = socket.getaddrinfo(*fwd.target, socket.AF_INET, socket.SOCK_STREAM)[0]
        target = socket.socket(family, kind, proto)
        try:
            target.setblocking(False)
            code = target.connect_ex(address)
            poller = select.poll()
            poller.register(target, select.POLLOUT)
            deadline = time.monotonic() + fwd.connect_timeout
            while code in (errno.EINPROGRESS, errno.EAGAIN) and not poller.poll(_POLL_MS // 2):
                if self.aborted or time.monotonic() > deadline:
                    raise ConnectionAbortedError("cut, or timed out, while connecting")
            if code in (errno.EINPROGRESS, errno.EAGAIN):
                code = target.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if code:
                raise OSError(code, os.strerror(code))
            target.setblocking(True)
            target.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except BaseException:
            target.close()
            raise
        return target

    def abort(self) -> None:
        """Reset both sides: every thread of the connection ends, the last one closes the sockets (a RST)."""
        with self.lock:
            if self.aborted:
                return
            self.aborted = True
            if not self.closed:
                for s in (self.client, self.target):
                    if s is not None:
                        try:
                            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _RESET)
                            s.shutdown(socket.SHUT_RD)  # wakes its reader (Linux), sends nothing
                        except OSError:
                            pass
        for pipe in self.pipes.values():
            pipe.wake()

    def _close(self) -> None:
        with self.lock:
            self.closed = True
            for s in (self.client, self.target):
                if s is not None:
                    s.close()
        self.forwarder._forget(self)
        self.done.set()


class Forwarder:
    """A TCP forwarder 127.0.0.1:`listen_port` -> `target` (host, port) that injects faults; a context manager.

    For each connection accepted it connects to the target and forwards the bytes both ways, every chunk read
    (one recv) through a queue per direction with its release time: a chunk is delivered `delay_s` after it
    was read, a chunk "lost" (probability `loss`) `retransmit_s` later still, as TCP delivers a retransmitted
    segment, and everything behind it waits for it (head-of-line blocking). Bytes are never reordered nor
    dropped: a TCP user sees loss only as late bytes. stall() holds delivery (the bytes queue up, as for a
    peer that stopped) until resume(); cut() resets every connection, both sides, and each new one until
    restore(). A chunk due at once (no delay, loss nor stall, nothing queued) is written by the thread that
    read it: no hand-over between threads.

    listen_port: 0 picks a free port (`port`, `endpoint` say which). delay_s: [s] each chunk is delivered that
    long after it was read, both ways. loss: probability that a chunk is "lost" and delivered `retransmit_s` [s]
    later still (its retransmission), holding everything behind it; drawn from a random.Random per connection
    and direction, seeded from `seed` (None: unseeded), so a run that reads the same chunks draws the same.
    max_queue_bytes: queued bytes at which a direction stops reading (the sender then blocks, as on a real link
    whose peer stopped); None: no limit. delay_s, loss and retransmit_s may be set while it runs; stall(),
    resume(), cut() and restore() likewise, from any thread.
    """

    def __init__(
        self,
        target: tuple[str, int],
        listen_port: int = 0,
        delay_s: float = 0.0,
        loss: float = 0.0,
        retransmit_s: float = 0.2,
        seed: int | None = 0,
        max_queue_bytes: int | None = None,
        connect_timeout: float = 2.0,
    ):
        self.target = (str(target[0]), int(target[1]))
        self.delay_s, self.loss, self.retransmit_s = delay_s, loss, retransmit_s
        self.seed, self.max_queue_bytes, self.connect_timeout = seed, max_queue_bytes, connect_timeout
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._stalled = {d: False for d in DIRECTIONS}
        self._cut = False
        self._closed = False
        self._connections: set[_Connection] = set()
        self._ended: list[_Connection] = []  # their counters stay in stats()
        self._threads: list[threading.Thread] = []
        self._accepted = self._refused = self._target_failures = self._linked = 0
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind(("127.0.0.1", listen_port))
            self._listener.listen(64)
        except OSError:
            self._listener.close()
            raise
        self.port: int = self._listener.getsockname()[1]
        self._wake_r, self._wake_w = os.pipe()
        self._accepting = threading.Thread(target=self._accept_loop, daemon=True, name=f"link-faults-{self.port}")
        self._track(self._accepting)
        self._accepting.start()

    # faults

    @property
    def delay_s(self) -> float:
        return self._delay_s

    @delay_s.setter
    def delay_s(self, value: float) -> None:
        if not value >= 0.0:
            raise ValueError(f"delay_s must be >= 0, got {value}")
        self._delay_s = float(value)

    @property
    def loss(self) -> float:
        return self._loss

    @loss.setter
    def loss(self, value: float) -> None:
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"loss must be in [0, 1], got {value}")
        self._loss = float(value)

    @property
    def retransmit_s(self) -> float:
        return self._retransmit_s

    @retransmit_s.setter
    def retransmit_s(self, value: float) -> None:
        if not value >= 0.0:
            raise ValueError(f"retransmit_s must be >= 0, got {value}")
        self._retransmit_s = float(value)

    @property
    def endpoint(self) -> str:
        """The forwarder's listening side as a Zenoh locator."""
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def stalled(self) -> frozenset[str]:
        """The directions stalled now (empty: none; it is false then)."""
        return frozenset(d for d, s in self._stalled.items() if s)

    def stall(self, direction: str | None = None) -> None:
        """Deliver nothing in `direction` (None: both) from now on: the bytes queue up, in order. A chunk read
        after stall() returns is held; one read before it is either delivered by then or held too."""
        self._set_stalled(direction, True)

    def resume(self, direction: str | None = None) -> None:
        """Deliver again in `direction` (None: both): the queue drains in order, what is overdue at once."""
        self._set_stalled(direction, False)

    def _set_stalled(self, direction: str | None, value: bool) -> None:
        with self._lock:
            for d in _directions(direction):
                self._stalled[d] = value
            pipes = [c.pipes[d] for c in self._connections for d in DIRECTIONS]
        for pipe in pipes:
            with pipe.lock:
                pipe.ready.notify_all()
        if value:  # a chunk read from now on is held: wait for a write begun before (a blocked one: not long)
            deadline = time.monotonic() + STALL_WAIT
            for pipe in pipes:
                while pipe.direction in self.stalled and pipe.writing and time.monotonic() < deadline:
                    time.sleep(0.0002)

    @property
    def is_cut(self) -> bool:
        return self._cut

    def cut(self, wait: float = 1.0) -> None:
        """Reset every connection (a RST to both sides) and each new one until restore(); wait up to `wait`
        [s] for the connections' sockets to be closed."""
        with self._lock:
            self._cut = True
            connections = list(self._connections)
        for c in connections:
            c.abort()
        deadline = time.monotonic() + wait
        for c in connections:
            c.done.wait(max(0.0, deadline - time.monotonic()))

    def restore(self) -> None:
        """Accept and forward new connections again (the cut ones stay closed)."""
        with self._lock:
            self._cut = False

    # counters

    def stats(self) -> dict:
        """Connections accepted, refused (while cut), whose target could not be reached, and open now; per
        direction the bytes and chunks delivered, the chunks held by loss, the bytes read and those queued."""
        with self._lock:
            connections = [*self._ended, *self._connections]
            out = {
                "accepted": self._accepted,
                "refused": self._refused,
                "target_failures": self._target_failures,
                "linked": self._linked,
                "open": len(self._connections),
            }
        for d in DIRECTIONS:
            totals = dict.fromkeys(("bytes", "chunks", "lost", "read_bytes", "queued_bytes"), 0)
            for c in connections:
                p = c.pipes[d]
                with p.lock:
                    for name in totals:
                        totals[name] += getattr(p, name)
            out[d] = totals
        return out

    def wait_linked(self, count: int = 1, timeout: float = 5.0) -> bool:
        """Wait until `count` connections have reached the target since the start, at most `timeout` [s]."""
        with self._changed:
            return self._changed.wait_for(lambda: self._linked >= count, timeout)

    # the listener

    def _accept_loop(self) -> None:
        poller = select.poll()
        poller.register(self._listener, select.POLLIN)
        poller.register(self._wake_r, select.POLLIN)
        index = 0
        while True:
            events = dict(poller.poll())
            if self._closed or self._wake_r in events:
                return
            try:
                client, _ = self._listener.accept()
            except OSError:
                continue
            with self._lock:
                refuse = self._cut or self._closed
                if refuse:
                    self._refused += 1
                else:
                    self._accepted += 1
                    self._threads = [t for t in self._threads if t.ident is None or t.is_alive()]  # (or to start)
            if refuse:
                client.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _RESET)
                client.close()
                continue
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            connection = _Connection(self, index, client)
            index += 1
            with self._lock:
                self._connections.add(connection)
            connection.start()

    def _track(self, thread: threading.Thread) -> None:
        with self._lock:
            self._threads.append(thread)

    def _forget(self, connection: _Connection) -> None:
        with self._lock:
            if connection in self._connections:
                self._connections.discard(connection)
                self._ended.append(connection)

    # the end

    def close(self) -> None:
        """Stop: reset every connection, stop listening, join every thread (at most JOIN_WITHIN s)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            connections = list(self._connections)
        os.write(self._wake_w, b"x")
        for c in connections:
            c.abort()
        deadline = time.monotonic() + JOIN_WITHIN
        self._accepting.join(max(0.0, deadline - time.monotonic()))
        with self._lock:  # the listener is done: no connection comes after these
            connections = list(self._connections)
        for c in connections:  # one accepted meanwhile too
            c.abort()
        for c in connections:  # set by its last thread, as it ends
            c.done.wait(max(0.0, deadline - time.monotonic()))
        for t in self.threads():
            if t is not threading.current_thread():
                t.join(max(0.0, deadline - time.monotonic()))
        self._listener.close()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def threads(self) -> list[threading.Thread]:
        """The forwarder's threads still running."""
        with self._lock:
            return [t for t in self._threads if t.is_alive()]

    def __enter__(self) -> Forwarder:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()
