"""Integration tests of bus/ on real Zenoh sessions and real processes, on 127.0.0.1 only.

The test process hosts an `EmbeddedRouter` (ephemeral loopback port) and often the subscriber;
peers run ``tests/peers/bus_peer.py`` in their own process group and are killed by PID (their
group id) on every path. Waits are conditions with deadlines, never fixed sleeps.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bus.clock import RunClock
from bus.impairment import BernoulliLoss, ImpairmentConfig, LinkImpairment
from bus.keys import RunKeys
from bus.liveliness import LivelinessWatcher
from bus.session import EmbeddedRouter, open_session
from bus.subscription import PoseSubscriber, ReceivedPose
from tests.helpers.peers import SIGKILL_DETECT_BOUND_S, Peer, start_peer

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

ROOT = Path(__file__).resolve().parents[1]
PEER = ROOT / "tests" / "peers" / "bus_peer.py"
PYTHON = sys.executable

SIGSTOP_DETECT_BOUND_S = 2.0  # lease 1000 ms, keep_alive 4: about 0.9 s expected
EXIT_DEADLINE_S = 5.0




@pytest.fixture
def router() -> Iterator[EmbeddedRouter]:
    with EmbeddedRouter() as r:
        yield r


@pytest.fixture
def peers() -> Iterator[list[Peer]]:
    started: list[Peer] = []
    try:
        yield started
    finally:
        for p in started:
            p.kill_group()




def collect(sub: PoseSubscriber, clock: RunClock, n: int, timeout_s: float,
            poll_s: float = 0.001) -> list[ReceivedPose]:
    """Drain `sub` about every millisecond until `n` copies arrived or the deadline."""
    got: list[ReceivedPose] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        got.extend(sub.drain(clock.now()))
        time.sleep(poll_s)
    return got


def latency_report(name: str, got: list[ReceivedPose]) -> np.ndarray:
    lat = np.array([r.t_receive_s - r.t_source_s for r in got])
    print(f"\n{name}: n={lat.size} receive-source latency p50 {np.median(lat) * 1e3:.3f} ms, "
          f"p99 {np.percentile(lat, 99) * 1e3:.3f} ms, max {lat.max() * 1e3:.3f} ms")
    return lat


def assert_contiguous(got: list[ReceivedPose], first: int | None = None) -> None:
    seqs = [r.seq for r in got]
    if first is not None:
        assert seqs[0] == first
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "sequence numbers not contiguous"


# --------------------------------------------------------------------------- pose streams


def test_subscriber_first_receives_every_sample_in_order(router, peers):
    run_id, car = "itest-subfirst", "car0"
    keys = RunKeys(run_id)
    epoch = time.time()
    clock = RunClock(epoch)
    with open_session(router.peer_settings()) as s:
        sub = PoseSubscriber(s, keys.pose(car), car, clock=clock, fifo_capacity=256)
        start_peer(peers, router, "publish", run_id, car, epoch, "--rate-hz", "100",
                   "--count", "150", "--wait-subscriber-s", "10")
        got = collect(sub, clock, 150, timeout_s=10.0)
        assert len(got) == 150
        assert_contiguous(got, first=0)  # the publisher waited for matching: nothing lost
        lat = latency_report("subscriber first, 100 Hz", got)
        assert np.all(lat > 0) and np.all(lat < 1.0)  # one host clock: causal and bounded
        assert sub.counters.seq_gaps == 0 and sub.counters.rejected == {}
        assert sub.counters.received == 150 and sub.counters.released == 150
        log = sub.take_log()
        assert log["seq"].tolist() == list(range(150))
        assert np.all(log["dropped"] == 0) and np.all(log["injected_delay_s"] == 0.0)
        assert np.array_equal(log["t_receive_s"], log["t_arrival_s"])
        assert sub.take_log()["seq"].size == 0  # take_log clears
        sub.close()


def test_publisher_first_then_late_subscriber_gets_a_contiguous_stream(router, peers):
    run_id, car = "itest-pubfirst", "car0"
    keys = RunKeys(run_id)
    epoch = time.time()
    clock = RunClock(epoch)
    with open_session(router.peer_settings()) as s:
        watcher = LivelinessWatcher(s, keys)
        start_peer(peers, router, "publish", run_id, car, epoch, "--rate-hz", "100")
        assert watcher.wait_for([car], timeout_s=10.0)
        sub = PoseSubscriber(s, keys.pose(car), car, clock=clock, fifo_capacity=256)
        got = collect(sub, clock, 100, timeout_s=10.0)
        assert len(got) >= 100
        assert got[0].seq > 0  # joined a running stream
        assert_contiguous(got)
        latency_report("publisher first, 100 Hz", got)
        sub.close()
        watcher.close()


def test_restarted_publisher_resumes(router, peers):
    run_id, car = "itest-restart", "car0"
    keys = RunKeys(run_id)
    epoch = time.time()
    clock = RunClock(epoch)
    with open_session(router.peer_settings()) as s:
        watcher = LivelinessWatcher(s, keys)
        sub = PoseSubscriber(s, keys.pose(car), car, clock=clock, fifo_capacity=256)
        first = start_peer(peers, router, "publish", run_id, car, epoch, "--rate-hz", "100",
                           "--wait-subscriber-s", "10")
        before = collect(sub, clock, 30, timeout_s=10.0)
        assert len(before) >= 30
        first.signal(signal.SIGKILL)
        assert watcher.wait_gone([car], timeout_s=SIGKILL_DETECT_BOUND_S + 1.0)
        last_seq = max(r.seq for r in before + sub.drain(clock.now()))  # + in flight
        t0 = time.monotonic()
        start_peer(peers, router, "publish", run_id, car, epoch, "--rate-hz", "100",
                   "--start-seq", "10000", "--wait-subscriber-s", "10")
        after = collect(sub, clock, 50, timeout_s=10.0)
        print(f"\nrestart: first sample {after[0].t_receive_s - clock.from_mono(t0):.3f} s "
              "after the new process was spawned")
        assert len(after) >= 50
        assert after[0].seq == 10000  # the new incarnation waited for the subscription
        assert_contiguous(after)
        assert sub.counters.seq_gaps == 10000 - last_seq - 1  # the jump is counted as a gap
        assert watcher.wait_for([car], timeout_s=5.0)
        sub.close()
        watcher.close()


def test_two_runs_on_one_router_are_isolated(router, peers):
    epoch = time.time()
    clock = RunClock(epoch)
    car = "car0"
    k1, k2 = RunKeys("itest-run1"), RunKeys("itest-run2")
    with open_session(router.peer_settings()) as s:
        w1 = LivelinessWatcher(s, k1)
        sub1 = PoseSubscriber(s, k1.pose(car), car, clock=clock, fifo_capacity=256)
        sub2 = PoseSubscriber(s, k2.pose(car), car, clock=clock, fifo_capacity=256)
        start_peer(peers, router, "publish", k1.run_id, car, epoch, "--x-m", "1.0",
                   "--wait-subscriber-s", "10")
        start_peer(peers, router, "publish", k2.run_id, car, epoch, "--x-m", "2.0",
                   "--wait-subscriber-s", "10")
        got1 = collect(sub1, clock, 50, timeout_s=10.0)
        got2 = collect(sub2, clock, 50, timeout_s=10.0)
        assert len(got1) >= 50 and len(got2) >= 50
        assert {r.x_m for r in got1} == {1.0}
        assert {r.x_m for r in got2} == {2.0}
        assert_contiguous(got1)
        assert_contiguous(got2)
        w1.poll()
        assert w1.alive == frozenset({car})
        assert {e.car_id for e in w1.events} == {car} and len(w1.events) == 1
        for x in (sub1, sub2, w1):
            x.close()


def test_receive_side_impairment_delays_and_drops_with_ground_truth(router, peers):
    run_id, car = "itest-impair", "car0"
    keys = RunKeys(run_id)
    epoch = time.time()
    clock = RunClock(epoch)
    cfg = ImpairmentConfig(delay_s=0.05, loss=BernoulliLoss(p=0.2), duplicate_p=0.1)
    with open_session(router.peer_settings()) as s:
        sub = PoseSubscriber(s, keys.pose(car), car, clock=clock,
                             impairment=LinkImpairment(cfg, seed=7), fifo_capacity=256)
        start_peer(peers, router, "publish", run_id, car, epoch, "--count", "100",
                   "--wait-subscriber-s", "10")
        got: list[ReceivedPose] = []
        deadline = time.monotonic() + 10.0
        while (sub.counters.received < 100 or sub.pending) and time.monotonic() < deadline:
            got.extend(sub.drain(clock.now()))
            time.sleep(0.001)
        c = sub.counters
        assert c.received == 100 and c.seq_gaps == 0
        assert c.released == 100 - c.dropped_by_impairment + c.duplicated_by_impairment
        assert len(got) == c.released and c.dropped_by_impairment > 0
        assert c.duplicated_by_impairment > 0
        for r in got:
            assert r.injected_delay_s == 0.05
            assert r.t_receive_s >= r.t_arrival_s + r.injected_delay_s
        log = sub.take_log(final=True)
        assert log["seq"].size == 100 + c.duplicated_by_impairment
        assert int(log["dropped"].sum()) == c.dropped_by_impairment
        assert int(log["duplicate"].sum()) == c.duplicated_by_impairment
        assert np.all(np.isnan(log["t_receive_s"][log["dropped"] == 1]))
        delivered = log["dropped"] == 0
        assert np.all(log["t_receive_s"][delivered] - log["t_arrival_s"][delivered] >= 0.05)
        # Decisions depend on the call order only (no outages): a replay with the same seed
        # over seq 0..99 (the arrival order, no gaps) drops exactly the logged samples.
        replay = LinkImpairment(cfg, seed=7)
        expect = [q for q in range(100) if not replay.decide(0.0, q)]
        assert sorted(log["seq"][log["dropped"] == 1].tolist()) == expect
        sub.close()


def test_a_full_fifo_stalls_the_session_and_is_detected(router, peers):
    run_id, car = "itest-fifo", "car0"
    keys = RunKeys(run_id)
    epoch = time.time()
    clock = RunClock(epoch)
    with open_session(router.peer_settings()) as s:
        sub = PoseSubscriber(s, keys.pose(car), car, clock=clock, fifo_capacity=16)
        probe = PoseSubscriber(s, keys.pose(car), car, clock=clock, fifo_capacity=1024)
        pub = start_peer(peers, router, "publish", run_id, car, epoch, "--rate-hz", "200",
                         "--wait-subscriber-s", "10", "--progress-every", "60")
        # `sub` is not drained while 60 samples are sent towards its 16 slots.
        assert pub.read_until("PROGRESS 60", timeout_s=10.0) is not None
        stalled = probe.drain(clock.now())  # before `sub` is drained
        kept = sub.drain(clock.now())  # the held-up backlog may flow in during this drain
        print(f"\nfull 16-slot FIFO: drained {len(kept)}; the session's other subscriber "
              f"(1024 slots, drained) had {len(stalled)} of 60 meanwhile")
        # Zenoh 1.10 does not drop at a full channel: it holds the session's delivery, so the
        # other subscriber of the same session is stalled too (one blocked sample in hand).
        assert sub.counters.fifo_full_drains == 1
        assert len(stalled) <= 17 and len(kept) >= 16
        more = collect(sub, clock, 60 - len(kept), timeout_s=10.0)
        seqs = [r.seq for r in kept + more]
        assert seqs[:60] == list(range(60))  # the backlog was held upstream, not lost
        assert sub.counters.seq_gaps == 0
        probe.close()
        sub.close()


# --------------------------------------------------------------------------- liveliness


def test_sigkill_is_detected_quickly(router, peers):
    run_id, car = "itest-kill", "car7"
    keys = RunKeys(run_id)
    with open_session(router.peer_settings()) as s:
        watcher = LivelinessWatcher(s, keys)
        peer = start_peer(peers, router, "token", run_id, car, time.time())
        assert watcher.wait_for([car], timeout_s=10.0)
        t_kill = time.monotonic()
        peer.signal(signal.SIGKILL)
        assert watcher.wait_gone([car], timeout_s=SIGKILL_DETECT_BOUND_S + 2.0, poll_s=0.0005)
        event = watcher.last_event(car, alive=False)
        assert event is not None
        detect_s = event.t_monotonic_s - t_kill
        print(f"\nSIGKILL detected after {detect_s * 1e3:.2f} ms")
        assert 0.0 <= detect_s < SIGKILL_DETECT_BOUND_S
        assert peer.proc.wait(timeout=5) == -signal.SIGKILL
        watcher.close()


def test_sigstop_is_detected_within_the_short_lease(router, peers):
    run_id, car = "itest-stop", "car8"
    keys = RunKeys(run_id)
    with open_session(router.peer_settings()) as s:
        watcher = LivelinessWatcher(s, keys)
        peer = start_peer(peers, router, "token", run_id, car, time.time())
        assert watcher.wait_for([car], timeout_s=10.0)
        t_stop = time.monotonic()
        peer.signal(signal.SIGSTOP)
        try:
            assert watcher.wait_gone([car], timeout_s=SIGSTOP_DETECT_BOUND_S + 2.0)
            event = watcher.last_event(car, alive=False)
            assert event is not None
            detect_s = event.t_monotonic_s - t_stop
            print(f"\nSIGSTOP (hung peer) detected after {detect_s:.3f} s")
            assert detect_s < SIGSTOP_DETECT_BOUND_S
        finally:
            peer.signal(signal.SIGCONT)
        # Resumed, the peer reconnects and its token comes back; then it stops cleanly.
        reappeared = watcher.wait_for([car], timeout_s=10.0)
        print(f"resumed peer's token back: {reappeared}")
        peer.signal(signal.SIGTERM)
        assert peer.proc.wait(timeout=EXIT_DEADLINE_S) == 0
        assert reappeared
        watcher.close()


# --------------------------------------------------------------------------- clean shutdown


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_every_role_exits_zero_on_signal(router, peers, signum):
    run_id = f"itest-exit-{int(signum)}"
    epoch = time.time()
    pub = start_peer(peers, router, "publish", run_id, "car0", epoch)
    sub = start_peer(peers, router, "subscribe", run_id, "car0", epoch)
    tok = start_peer(peers, router, "token", run_id, "car1", epoch)
    assert sub.read_until("RECV", timeout_s=10.0) is not None  # traffic flows
    for p in (pub, sub, tok):
        p.signal(signum)
    for p in (pub, sub, tok):
        try:
            code = p.proc.wait(timeout=EXIT_DEADLINE_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"peer {p.proc.args[2]} still running {EXIT_DEADLINE_S} s after {signum}")
        assert code == 0, p.stderr_text()
    tail = sub.rest(timeout_s=5.0)
    assert any(line.startswith("DONE ") for line in tail)
    recv = [line.split() for line in sub.lines if line.startswith("RECV ")]
    seqs = [int(r[1]) for r in recv]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert all(0.0 < float(r[2]) < 1.0 for r in recv)
    assert any(line.startswith("SENT ") for line in pub.rest(timeout_s=5.0))
