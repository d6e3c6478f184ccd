"""The telemetry sender thread: nothing lost, full queue waits (counted), failures counted."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from bus.keys import RunKeys
from bus.session import EmbeddedRouter, StopFlag, open_session
from formation.process import telemetry_sender as ts
from formation.process.telemetry import decode_chunk
from formation.process.telemetry_sender import TelemetrySender


def test_every_chunk_is_put_in_order_and_a_full_queue_waits_instead_of_dropping() -> None:
    got: list[bytes] = []

    def slow_put(p: bytes) -> None:
        time.sleep(0.0005)
        got.append(p)

    s = TelemetrySender(slow_put, capacity=4)
    payloads = [str(i).encode() for i in range(200)]
    for i, p in enumerate(payloads):
        s.submit("cars", i, p)
    assert s.close() == 0
    assert got == payloads  # none lost, none reordered
    c = s.counters
    assert c.sent == 200 and c.lost == {} and c.retries == 0
    assert c.queue_waits > 0 and c.queue_wait_max_s > 0.0  # the overflow was counted
    with pytest.raises(RuntimeError):
        s.submit("cars", 200, b"late")


def test_a_blocked_put_does_not_block_submit() -> None:
    release = threading.Event()
    got: list[bytes] = []

    def blocked_put(p: bytes) -> None:
        release.wait()
        got.append(p)

    s = TelemetrySender(blocked_put, capacity=16)
    for i in range(10):  # the control thread hands chunks over while the put is stuck
        s.submit("timing", i, b"x%d" % i)
    assert s.pending() == 10 and got == []
    release.set()
    assert s.close() == 0 and len(got) == 10


def test_failed_puts_are_retried_then_counted_as_lost_per_table(monkeypatch) -> None:
    monkeypatch.setattr(ts, "PUT_RETRY_S", 0.0)
    calls = {"n": 0}

    def flaky(p: bytes) -> None:
        calls["n"] += 1
        if p == b"never" or calls["n"] % 2 == 1:  # every first attempt fails
            raise RuntimeError("link closed")

    s = TelemetrySender(flaky)
    s.submit("cars", 0, b"ok")
    s.submit("links", 0, b"never")
    s.submit("cars", 1, b"ok")
    s.close()
    c = s.counters
    assert c.sent == 2 and c.lost == {"links": 1}
    assert c.retries == 1 + (ts.PUT_ATTEMPTS - 1)  # first "ok" once; "never" until given up
    assert c.as_dict()["lost_links"] == 1


def test_close_counts_what_it_could_not_send_and_the_counts_are_final() -> None:
    release = threading.Event()
    s = TelemetrySender(lambda p: release.wait(), capacity=8)
    for i in range(5):
        s.submit("cars", i, b"p")
    t0 = time.monotonic()
    unsent = s.close(timeout_s=0.2)
    assert time.monotonic() - t0 < 5.0
    assert unsent == 5  # four never left the queue, one is stuck in a put that outlived close
    assert s.counters.lost == {"cars": 5} and s.counters.sent == 0
    release.set()  # the abandoned put returns now: close already counted it
    s._thread.join(timeout=5.0)
    assert not s._thread.is_alive()
    assert s.counters.sent == 0 and s.counters.lost == {"cars": 5}


def test_close_waits_for_a_slow_put_that_ends_in_time() -> None:
    release = threading.Event()
    s = TelemetrySender(lambda p: release.wait(), capacity=8)
    s.submit("cars", 0, b"p")
    threading.Timer(0.1, release.set).start()  # the put returns during close's drain
    assert s.close(timeout_s=5.0) == 0
    assert s.counters.sent == 1 and s.counters.lost == {}
    assert not s._thread.is_alive()


@pytest.mark.integration
def test_a_car_warms_its_telemetry_path_with_an_empty_chunk_per_table() -> None:
    from formation.process.car import CarProcess
    from formation.scenario.document import load_scenario
    from tests.helpers.e2e import SCENARIOS

    scn = load_scenario(SCENARIOS / "paper.toml")
    with EmbeddedRouter() as router, open_session(router.peer_settings()) as s:
        sub = s.declare_subscriber(RunKeys("w9").telemetry("F1"), zenoh.handlers.FifoChannel(64))
        proc = CarProcess(scn, "F1", "w9", s, StopFlag())
        proc._declare()
        try:
            time.sleep(0.5)  # the subscription reaches the car's session
            proc.warm_up_telemetry()
            chunks = []
            deadline = time.monotonic() + 5.0
            while len(chunks) < 3 and time.monotonic() < deadline:
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(0.01)
                    continue
                chunks.append(decode_chunk(sample.payload.to_bytes()))
        finally:
            proc._undeclare()
            sub.undeclare()
    assert sorted((c.table, c.seq, c.n) for c in chunks) == [
        ("cars", 0, 0), ("links", 0, 0), ("timing", 0, 0)]
    assert proc.tables.seq == {"cars": 1, "links": 1, "timing": 1}  # the data starts at 1
    assert proc.sender.counters.sent == 3
