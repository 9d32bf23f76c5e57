"""The fault-injecting TCP forwarder on loopback: bytes intact and in order both ways, with and without faults;
delay, stall, cut and seeded loss as specified; every thread joined on close."""

from __future__ import annotations

import random
import socket
import struct
import threading
import time

import numpy as np
import pytest

from clients.checks.link_faults import JOIN_WITHIN, TO_CLIENT, TO_TARGET, Forwarder

FRAME = struct.Struct("<II")  # a small message: sequence number, body length; then the body


class EchoServer:
    """A loopback TCP server sending back what it reads, per connection; it notes how each connection ended."""

    def __init__(self):
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.address = self.listener.getsockname()
        self.ends: list[str] = []  # "eof" or "reset", one per connection ended
        self.received = 0  # bytes read, all connections
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self._threads = [threading.Thread(target=self._accept, daemon=True, name="echo-accept")]
        self._threads[0].start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            thread = threading.Thread(target=self._echo, args=(conn,), daemon=True, name="echo")
            with self._lock:
                self._sockets.append(conn)
                self._threads.append(thread)
            thread.start()

    def _echo(self, conn: socket.socket) -> None:
        end = "eof"
        try:
            while data := conn.recv(65536):
                with self._lock:
                    self.received += len(data)
                conn.sendall(data)
        except OSError:
            end = "reset"
        with self._lock:
            self.ends.append(end)
        try:
            conn.shutdown(socket.SHUT_WR)
        except OSError:
            pass

    def close(self) -> None:
        self.listener.shutdown(socket.SHUT_RDWR)
        self.listener.close()
        with self._lock:
            sockets, threads = list(self._sockets), list(self._threads)
        for s in sockets:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for t in threads:
            t.join(2.0)
        for s in sockets:
            s.close()


@pytest.fixture
def echo():
    server = EchoServer()
    yield server
    server.close()


@pytest.fixture(autouse=True)
def no_forwarder_thread_left():
    """Every test ends with no thread of a forwarder running (each closes its forwarders)."""
    yield
    left = [t.name for t in threading.enumerate() if t.name.startswith("link-faults")]
    assert not left


def connect(forwarder: Forwarder, timeout: float = 5.0) -> socket.socket:
    client = socket.create_connection(("127.0.0.1", forwarder.port), timeout=timeout)
    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return client


def read_exactly(sock: socket.socket, n: int) -> bytes:
    parts, got = [], 0
    while got < n:
        data = sock.recv(min(65536, n - got))
        if not data:
            raise EOFError(f"end of stream after {got} of {n} bytes")
        parts.append(data)
        got += len(data)
    return b"".join(parts)


def round_trip(sock: socket.socket, message: bytes = b"ping") -> float:
    start = time.monotonic()
    sock.sendall(message)
    assert read_exactly(sock, len(message)) == message
    return time.monotonic() - start


def frames(count: int, rng: np.random.Generator) -> list[bytes]:
    """`count` small messages, 0-120 bytes of random body each, numbered."""
    sizes = rng.integers(0, 121, count)
    return [FRAME.pack(k, int(n)) + rng.bytes(int(n)) for k, n in enumerate(sizes)]


def read_frames(sock: socket.socket, count: int) -> list[bytes]:
    out = []
    for _ in range(count):
        head = read_exactly(sock, FRAME.size)
        out.append(head + read_exactly(sock, FRAME.unpack(head)[1]))
    return out


def test_a_large_random_payload_arrives_intact_both_ways_and_the_end_of_stream_after_it(echo, rng):
    payload = rng.bytes(8 << 20)
    with Forwarder(echo.address) as forwarder, connect(forwarder) as client:
        sender = threading.Thread(target=lambda: (client.sendall(payload), client.shutdown(socket.SHUT_WR)))
        sender.start()
        back = read_exactly(client, len(payload))
        assert client.recv(1) == b""  # the echo's end of stream, passed on after the last byte
        sender.join()
        stats = forwarder.stats()
    assert back == payload
    assert stats[TO_TARGET]["bytes"] == stats[TO_CLIENT]["bytes"] == len(payload)
    assert stats["accepted"] == stats["linked"] == 1


@pytest.mark.parametrize(
    "faults", [{}, {"delay_s": 0.002, "loss": 0.3, "retransmit_s": 0.005}], ids=["no faults", "delay and loss"]
)
def test_many_small_messages_arrive_in_order_both_ways(echo, rng, faults):
    sent = frames(3000, rng)
    with Forwarder(echo.address, **faults) as forwarder, connect(forwarder) as client:
        sender = threading.Thread(target=lambda: [client.sendall(m) for m in sent])
        sender.start()
        back = read_frames(client, len(sent))
        sender.join()
        stats = forwarder.stats()
    assert back == sent
    total = sum(map(len, sent))
    assert stats[TO_TARGET]["bytes"] == stats[TO_CLIENT]["bytes"] == total
    if faults:
        assert stats[TO_TARGET]["lost"] > 0 and stats[TO_CLIENT]["lost"] > 0


def test_a_delay_is_added_each_way(echo):
    with Forwarder(echo.address, delay_s=0.05) as forwarder, connect(forwarder) as client:
        times = [round_trip(client) for _ in range(3)]
        forwarder.delay_s = 0.0  # changed while running
        undelayed = round_trip(client)
    assert all(0.1 <= t < 0.3 for t in times), times
    assert undelayed < 0.05


def test_a_stall_holds_delivery_and_resume_drains_it_in_order(echo, rng):
    sent = frames(200, rng)
    with Forwarder(echo.address) as forwarder, connect(forwarder) as client:
        round_trip(client)
        forwarder.stall()
        assert forwarder.stalled == {TO_TARGET, TO_CLIENT}
        for m in sent:
            client.sendall(m)
        client.settimeout(0.3)
        with pytest.raises(TimeoutError):
            client.recv(1)
        queued = forwarder.stats()[TO_TARGET]["queued_bytes"]
        forwarder.resume()
        assert not forwarder.stalled
        client.settimeout(5.0)
        back = read_frames(client, len(sent))
    assert queued == sum(map(len, sent))
    assert back == sent


def test_a_stall_of_one_direction_holds_that_direction_only(echo):
    with Forwarder(echo.address) as forwarder, connect(forwarder) as client:
        round_trip(client)
        before = echo.received
        forwarder.stall(TO_CLIENT)
        client.sendall(b"held on the way back")
        client.settimeout(0.3)
        with pytest.raises(TimeoutError):
            client.recv(1)
        reached_the_target = echo.received - before
        forwarder.resume(TO_CLIENT)
        client.settimeout(5.0)
        assert read_exactly(client, 20) == b"held on the way back"
    assert reached_the_target == 20


def test_a_cut_resets_both_sides_and_new_connections_until_restored(echo):
    with Forwarder(echo.address) as forwarder:
        client = connect(forwarder)
        round_trip(client)
        forwarder.cut()
        assert forwarder.is_cut
        with pytest.raises(ConnectionResetError):  # a reset, not an orderly end of stream
            client.recv(1)
        client.close()
        deadline = time.monotonic() + 2.0
        while not echo.ends and time.monotonic() < deadline:
            time.sleep(0.01)
        assert echo.ends == ["reset"]  # the target's side was reset too

        assert_reset(forwarder)  # the kernel accepts; the forwarder resets it at once

        forwarder.restore()
        with connect(forwarder) as again:
            round_trip(again)
        stats = forwarder.stats()
    assert stats["accepted"] == 2 and stats["refused"] == 1 and stats["linked"] == 2


def assert_reset(forwarder: Forwarder) -> None:
    """A new connection to the forwarder is reset (as it is accepted, or at its first read)."""
    with pytest.raises(ConnectionResetError):
        with connect(forwarder) as client:
            client.recv(1)


def test_a_target_that_is_not_there_resets_the_connection():
    with socket.create_server(("127.0.0.1", 0)) as placeholder:
        address = placeholder.getsockname()  # free, and nobody listens there once it is closed
    with Forwarder(address) as forwarder:
        assert_reset(forwarder)
        deadline = time.monotonic() + 2.0
        while forwarder.stats()["target_failures"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert forwarder.stats()["target_failures"] == 1


def lost_in_a_ping_pong(echo, seed: int, count: int = 300) -> dict:
    """Chunks held by loss (20 %) in `count` round trips of one message each (one chunk a message each way)."""
    with Forwarder(echo.address, loss=0.2, retransmit_s=0.001, seed=seed) as forwarder, connect(forwarder) as c:
        for k in range(count):
            round_trip(c, FRAME.pack(k, 0))
        stats = forwarder.stats()
    return {d: stats[d]["lost"] for d in (TO_TARGET, TO_CLIENT)}


def test_loss_with_a_seed_holds_the_same_chunks_every_run(echo):
    first, second, other = lost_in_a_ping_pong(echo, 7), lost_in_a_ping_pong(echo, 7), lost_in_a_ping_pong(echo, 8)
    assert first == second
    # the draws are one random.Random per connection and direction, seeded "<seed>/<connection>/<direction>"
    draws = {d: random.Random(f"7/0/{d}") for d in (TO_TARGET, TO_CLIENT)}
    expected = {d: sum(r.random() < 0.2 for _ in range(300)) for d, r in draws.items()}
    assert first == expected
    assert 30 < first[TO_TARGET] < 90
    assert other != first


def test_a_lost_chunk_holds_everything_behind_it(echo):
    with Forwarder(echo.address, loss=1.0, retransmit_s=0.1) as forwarder, connect(forwarder) as client:
        start = time.monotonic()
        client.sendall(b"first")
        while forwarder.stats()[TO_TARGET]["read_bytes"] < 5:
            time.sleep(0.001)
        forwarder.loss = 0.0  # the next chunk is not lost, yet waits for the first (head-of-line blocking)
        client.sendall(b"second")
        back = read_exactly(client, 11)
        took = time.monotonic() - start
    assert back == b"firstsecond"
    assert 0.1 <= took < 0.4  # the first held 0.1 s to the target; its echo, the second, not held again


def test_a_full_queue_stops_reading_and_the_sender_waits(echo, rng):
    payload = rng.bytes(16 << 20)
    with Forwarder(echo.address, max_queue_bytes=256 << 10) as forwarder, connect(forwarder) as client:
        round_trip(client)
        forwarder.stall(TO_TARGET)
        done = threading.Event()
        sender = threading.Thread(target=lambda: (client.sendall(payload), done.set()))
        sender.start()
        time.sleep(0.3)
        queued = forwarder.stats()[TO_TARGET]["queued_bytes"]
        blocked = not done.is_set()
        forwarder.resume()
        back = read_exactly(client, len(payload))
        sender.join()
    assert blocked
    assert queued <= (256 << 10) + 65536
    assert back == payload


def test_fault_values_out_of_range_are_refused(echo):
    with Forwarder(echo.address) as forwarder:
        for name, value in (("loss", 1.5), ("loss", -0.1), ("delay_s", -1.0), ("retransmit_s", float("nan"))):
            with pytest.raises(ValueError):
                setattr(forwarder, name, value)
        with pytest.raises(ValueError):
            forwarder.stall("sideways")


def test_close_joins_every_thread_within_a_second_whatever_the_connections_are_doing(echo):
    before = set(threading.enumerate())
    forwarder = Forwarder(echo.address, delay_s=0.5)
    try:
        clients = [connect(forwarder) for _ in range(3)]
        assert forwarder.wait_linked(3)
        clients[0].sendall(b"queued for half a second")
        forwarder.stall(TO_CLIENT)
        clients[1].sendall(b"x" * 100_000)  # echoed, then held by the stall
        threads = sorted(t.name.split("-", 3)[-1] for t in forwarder.threads())
    finally:
        start = time.monotonic()
        forwarder.close()
        took = time.monotonic() - start
    assert len(threads) == 1 + 4 * 3, " ".join(threads)  # the listener; per connection two readers and two senders
    assert took < JOIN_WITHIN
    assert not forwarder.threads()
    assert [t for t in set(threading.enumerate()) - before if not t.name.startswith("echo")] == []
    for c in clients:
        c.settimeout(2.0)
        with pytest.raises(ConnectionResetError):
            c.recv(1)
        c.close()
    with pytest.raises(OSError):
        connect(forwarder, timeout=1.0)  # no longer listening
    forwarder.close()  # a second close is harmless


def test_close_does_not_wait_for_a_target_that_never_answers():
    """A listener whose backlog is full drops new SYNs: a connection to it neither completes nor fails."""
    with socket.create_server(("127.0.0.1", 0), backlog=0) as hole:
        filling = [socket.socket() for _ in range(4)]
        for s in filling:
            s.setblocking(False)
            s.connect_ex(hole.getsockname())
        try:
            forwarder = Forwarder(hole.getsockname(), connect_timeout=30.0)
            client = connect(forwarder)
            deadline = time.monotonic() + 2.0
            while len(forwarder.threads()) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
            connecting = [t.name for t in forwarder.threads()]
            start = time.monotonic()
            forwarder.close()
            took = time.monotonic() - start
            client.close()
        finally:
            for s in filling:
                s.close()
    assert any(name.endswith("read-client") for name in connecting)  # it was connecting still
    assert took < JOIN_WITHIN
    assert forwarder.stats()["linked"] == 0 and not forwarder.threads()
