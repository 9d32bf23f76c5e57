"""The process transport's local parts: the inbox (arrival order, wake-ups, timeouts that hold) and the real-time
priority."""

import threading
import time

import pytest

from service.network.transport import Inbox


def test_items_come_out_in_arrival_order_and_an_empty_inbox_answers_none():
    inbox = Inbox()
    for k in range(5):
        inbox.put("m", k)
    assert [inbox.get(timeout=0.0)[1] for _ in range(5)] == list(range(5))
    assert inbox.get(timeout=0.0) is None


def test_a_put_from_another_thread_wakes_a_waiting_get():
    inbox = Inbox()
    timer = threading.Timer(0.05, inbox.put, args=("late", 1))
    start = time.monotonic()
    timer.start()
    item = inbox.get(timeout=5.0)
    waited = time.monotonic() - start
    timer.join()
    assert item == ("late", 1, None)
    assert 0.04 < waited < 1.0


def test_a_timeout_holds_after_an_item_was_taken_while_the_inbox_was_signalled():
    """A put frees the inbox's lock; the item may be taken without it, which leaves the lock free on an empty
    inbox. The next get must then wait its whole timeout, neither return at once nor wait for the next put
    (here 0.5 s later). queue.SimpleQueue on CPython 3.11 can wait for that put when the deadline passes
    inside its call: with the two cores kept busy, 1 in 14611 rounds of a 1 us wait (never in 14451 rounds
    of this inbox)."""
    inbox = Inbox()
    for _ in range(3):
        waker = threading.Timer(0.01, inbox.put, args=("first",))
        waker.start()
        assert inbox.get(timeout=2.0)[0] == "first"  # the put freed the lock and this get took it back
        inbox.put("second")  # frees the lock again ...
        assert inbox.get(timeout=0.0)[0] == "second"  # ... and the item is taken without it
        rescue = threading.Timer(0.5, inbox.put, args=("rescue",))
        rescue.start()
        start = time.monotonic()
        item = inbox.get(timeout=0.05)
        waited = time.monotonic() - start
        rescue.cancel()
        waker.join()
        rescue.join()
        assert item is None
        assert 0.04 < waited < 0.3


def test_a_timeout_is_kept_when_nothing_comes():
    inbox = Inbox()
    start = time.monotonic()
    assert inbox.get(timeout=0.05) is None
    assert 0.04 < time.monotonic() - start < 1.0


def test_realtime_priority_applies_to_the_thread_and_the_threads_it_starts_or_says_what_it_needs(tmp_path):
    """In a child process (the test runner's own scheduling is left alone)."""
    import subprocess
    import sys

    import pytest

    from models.errors import ConfigError
    from service.network.transport import realtime_priority

    realtime_priority(None)  # nothing to do
    with pytest.raises(ConfigError, match="1-99"):
        realtime_priority(0)
    probe = (
        "import os, threading\n"
        "from service.network.transport import realtime_priority\n"
        "from models.errors import ConfigError\n"
        "try:\n"
        "    realtime_priority(3)\n"
        "except ConfigError as err:\n"
        "    print('refused', err); raise SystemExit\n"
        "seen = []\n"
        "t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0))); t.start(); t.join()\n"
        "print(os.sched_getscheduler(0) == os.SCHED_FIFO, seen == [os.SCHED_FIFO], "
        "os.sched_getparam(0).sched_priority)\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60).stdout.split()
    if out[0] == "refused":
        assert "CAP_SYS_NICE" in " ".join(out)
        pytest.skip("this machine may not raise a priority: the refusal's message was checked")
    assert out == ["True", "True", "3"]


def test_a_second_service_whose_links_come_up_late_is_still_refused(tcp_endpoints):
    """The owner check hears from its named peers: here the second service's session opens before the
    first service listens, so its link comes up a retry later (a question asked at once would reach nobody,
    and the check used to let it drive the cell)."""
    from service.network.node import check_owner
    from service.network.transport import Endpoints, TransportError, alive_key, declare_who, open_session

    first_at, second_at = tcp_endpoints(2)
    named = Endpoints(connect=(first_at,))
    second = open_session(Endpoints(listen=(second_at,), connect=(first_at,)))
    try:
        with open_session(Endpoints(listen=(first_at,))) as first:
            token = first.liveliness().declare_token(alive_key("owned", "service"))
            start = time.monotonic()
            with pytest.raises(TransportError, match="already has a coordination service"):
                check_owner(second, "owned", named, timeout=5.0)
            assert time.monotonic() - start < 5.0
            token.undeclare()
        with open_session(Endpoints(listen=(first_at,))) as plant:  # a plant there, no service: let through
            who = declare_who(plant, "owned", "plant", Endpoints(listen=(first_at,)))
            start = time.monotonic()
            check_owner(second, "owned", named, timeout=5.0)
            assert time.monotonic() - start < 3.0, "every named peer answered: no reason to wait longer"
            who.undeclare()
    finally:
        second.close()


def test_a_second_service_is_refused_on_its_owners_answer_before_the_token_shows(tcp_endpoints):
    """The owner's answer to WHO alone refuses: the token's arrival is not waited for."""
    from service.network import node
    from service.network.transport import Endpoints, TransportError, declare_who, open_session

    first_at, second_at = tcp_endpoints(2)
    with open_session(Endpoints(listen=(first_at,))) as first, \
            open_session(Endpoints(listen=(second_at,), connect=(first_at,))) as second:
        who = declare_who(first, "owned", "service", Endpoints(listen=(first_at,)))
        with pytest.raises(TransportError, match="already has a coordination service"):
            node.check_owner(second, "owned", Endpoints(connect=(first_at,)), timeout=5.0)
        who.undeclare()


def test_through_a_router_the_owner_check_hears_the_router_and_the_owner_behind_it(tcp_endpoints):
    """A service naming only a router: the router answers WHO for every cell, so a cell with no service lets
    it through at once (it used to wait the whole PEERS_TIMEOUT), and one with a service refuses it."""
    from service.network.node import PEERS_TIMEOUT, check_owner
    from service.network.transport import Endpoints, TransportError, declare_who, open_session, wait_for_queryable

    router_at, owner_at, second_at = tcp_endpoints(3)
    router_endpoints = Endpoints(listen=(router_at,), mode="router")
    with open_session(router_endpoints) as router, \
            open_session(Endpoints(listen=(second_at,), connect=(router_at,))) as second:
        who = declare_who(router, "*", "router", router_endpoints)
        start = time.monotonic()
        check_owner(second, "routed", Endpoints(connect=(router_at,)), timeout=1.0)
        assert time.monotonic() - start < PEERS_TIMEOUT / 2
        with open_session(Endpoints(listen=(owner_at,), connect=(router_at,))) as owner:
            owner_who = declare_who(owner, "routed", "service", Endpoints(listen=(owner_at,)))
            assert wait_for_queryable(second, "tandem/routed/service/query/who", 5.0)  # known through the router
            with pytest.raises(TransportError, match="already has a coordination service"):
                check_owner(second, "routed", Endpoints(connect=(router_at,)), timeout=1.0)
            owner_who.undeclare()
        who.undeclare()


def test_a_handled_subscriber_runs_on_zenohs_thread_under_the_lock_and_hands_errors_to_the_main_thread():
    from service.network.transport import Endpoints, open_session

    inbox = Inbox()
    seen, done = [], threading.Event()

    def handler(payload, sent):
        seen.append((payload, threading.current_thread() is threading.main_thread(), inbox.lock.locked()))
        if payload == b"bad":
            raise ValueError("a handler's own error")
        done.set()

    with open_session(Endpoints()) as session:
        subscriber = session.declare_subscriber("tandem/test/handled", inbox.handled(handler))
        publisher = session.declare_publisher("tandem/test/handled")
        with inbox.lock:  # the main thread's turn: the handler waits for it
            publisher.put(b"first")
            time.sleep(0.2)
            assert seen == []
        assert done.wait(5.0)
        assert seen == [(b"first", False, True)]
        publisher.put(b"bad")
        tag, error, _ = inbox.get(timeout=5.0)
        assert tag == "error" and isinstance(error, ValueError)
        publisher.put(b"after")  # after an error nothing more runs: the main thread is on its way out
        time.sleep(0.2)
        assert [p for p, _, _ in seen] == [b"first", b"bad"]
        try:  # and check() raises it, for an error that came after the main thread's last get
            inbox.check()
        except ValueError as err:
            assert err is error
        else:
            raise AssertionError("check() did not raise the handler's error")
        subscriber.undeclare()
        publisher.undeclare()

    closed, ran, early = Inbox(), [], threading.Event()
    with open_session(Endpoints()) as session:
        subscriber = session.declare_subscriber("tandem/test/closed",
                                                closed.handled(lambda p, s: (ran.append(p), early.set())))
        publisher = session.declare_publisher("tandem/test/closed")
        publisher.put(b"early")
        assert early.wait(5.0)
        closed.close()
        publisher.put(b"late")
        time.sleep(0.2)
        assert ran == [b"early"]
        subscriber.undeclare()
        publisher.undeclare()


def test_the_loop_meter_times_the_main_thread_whoever_ticks():
    """A robot's handlers tick its meter on Zenoh's thread; the main thread's CPU is still the main thread's."""
    from service.network.transport import LoopMeter

    meter = LoopMeter()

    def spin_and_tick():
        for _ in range(200):
            end = time.thread_time() + 0.0005
            while time.thread_time() < end:
                pass
            meter.tick()

    worker = threading.Thread(target=spin_and_tick)
    worker.start()
    worker.join()  # the main thread idles meanwhile
    report = meter.report()
    assert report["cycles"] == 199
    assert report["main_thread_cpu_us_per_cycle"] < 100.0  # the worker spent 500 us a cycle
    assert report["cpu_us_per_cycle"] > 400.0


def test_the_loop_meter_ends_at_the_last_cycle_not_at_the_report():
    """A process reports at exit, after the cell's shutdown and its record's writing: neither that wall time
    nor that CPU time is the loop's."""
    from service.network.transport import LoopMeter

    now, cpu = [100.0], [5.0, 2.0]
    meter = LoopMeter(clock=lambda: now[0], cpu_clock=lambda: (cpu[0], cpu[1]))
    for _ in range(129):
        meter.tick()
        now[0] += 0.001  # a 1 ms cycle
        cpu[0] += 0.0005  # 500 us of the process's CPU a cycle
        cpu[1] += 0.0003  # 300 us of it on the main thread
    now[0] += 0.3  # the shutdown and the record, after the last cycle
    cpu[0] += 0.05
    cpu[1] += 0.05
    report = meter.report()
    assert report["cycles"] == 128
    assert report["wall_s"] == pytest.approx(0.128, abs=1e-9)
    assert report["cycles_per_s"] == pytest.approx(1000.0, rel=1e-9)
    assert report["cpu_us_per_cycle"] == pytest.approx(500.0, rel=1e-9)
    assert report["main_thread_cpu_us_per_cycle"] == pytest.approx(300.0, rel=1e-9)


def test_a_process_keeps_the_newest_samples_only():
    """Per-message samples are bounded: a cell that runs for hours keeps constant memory."""
    from service.network.transport import RECENT_SAMPLES, latency_stats, recent_samples

    samples = recent_samples()
    samples.extend(range(RECENT_SAMPLES + 10))
    assert len(samples) == RECENT_SAMPLES and samples[0] == 10
    assert latency_stats(samples)["count"] == RECENT_SAMPLES
    assert latency_stats(samples)["max"] == RECENT_SAMPLES + 9


def test_waiting_for_subscribers_and_queryables_waits_until_one_is_there():
    """A zenoh MatchingStatus is true as an object whatever it says: both waits used to return at once."""
    import pytest

    from service.network.transport import (
        Endpoints,
        TransportError,
        open_session,
        wait_for_queryable,
        wait_for_subscribers,
    )

    never = threading.Event()
    with open_session(Endpoints()) as session:
        publisher = session.declare_publisher("tandem/test/matching")
        with pytest.raises(TransportError, match="nobody subscribes to tandem/test/matching"):
            wait_for_subscribers([publisher], 0.2, never)
        assert not wait_for_queryable(session, "tandem/test/matching/query", 0.2)
        subscriber = session.declare_subscriber("tandem/test/matching", lambda sample: None)
        queryable = session.declare_queryable("tandem/test/matching/query", lambda query: None)
        wait_for_subscribers([publisher], 5.0, never)
        assert wait_for_queryable(session, "tandem/test/matching/query", 5.0)
        for entity in (publisher, subscriber, queryable):
            entity.undeclare()


def test_only_every_stamp_every_th_tick_carries_its_send_time():
    import struct
    import time

    from service.network.transport import STAMP_EVERY, send_stamp

    before = time.monotonic_ns()
    stamped = [send_stamp(tick) for tick in range(3 * STAMP_EVERY + 1)]
    after = time.monotonic_ns()
    assert [t for t, s in enumerate(stamped) if s is not None] == [0, STAMP_EVERY, 2 * STAMP_EVERY, 3 * STAMP_EVERY]
    for s in filter(None, stamped):
        assert before <= struct.unpack("<q", s)[0] <= after
