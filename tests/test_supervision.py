"""Telling a dead launcher from this process's own lost link, freeze or starvation.

`bus.liveliness.BusLink` (disturbances: transport events, execution gaps) and
`bus.liveliness.SupervisorWatch` (the launcher-gone verdict): pure logic with a fake session and
clock, then a real router process frozen with SIGSTOP between two checks of a real session.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

from bus.liveliness import (
    RECONNECT_GRACE_S,
    BusLink,
    LivelinessEvent,
    SupervisorWatch,
)
from tests.helpers.e2e import ROOT


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class _Info:
    """``session.info`` with transport events that the test fires by hand."""

    def __init__(self) -> None:
        self.up = True
        self.callback = None

    def routers_zid(self) -> list[str]:
        return ["r"] if self.up else []

    def peers_zid(self) -> list[str]:
        return []

    def declare_transport_events_listener(self, callback, history=False):
        self.callback = callback
        return SimpleNamespace(undeclare=lambda: None)

    def fire(self, opened: bool) -> None:
        import zenoh

        kind = zenoh.SampleKind.PUT if opened else zenoh.SampleKind.DELETE
        self.callback(SimpleNamespace(kind=kind))


def _link(lease_s: float = 1.0) -> tuple[BusLink, _Info, _Clock]:
    info, clock = _Info(), _Clock()
    return BusLink(SimpleNamespace(info=info), lease_s=lease_s, mono_fn=clock), info, clock


def _run(link: BusLink, clock: _Clock, seconds: float, step_s: float = 0.1) -> None:
    """A running process: checks its link every step_s for `seconds`."""
    end = clock.t + seconds
    while clock.t < end - 1e-9:
        clock.t += step_s
        link.connected()


def test_a_transport_closed_and_reopened_between_two_checks_is_a_disturbance():
    link, info, clock = _link()
    _run(link, clock, 3.0)
    assert link.settled() and link.losses == 0
    clock.t += 0.05
    info.fire(opened=False)  # lost and re-established while nobody checked:
    info.fire(opened=True)  # connected() is True before and after
    clock.t += 0.05
    assert link.connected()
    assert link.losses == 1 and not link.settled()
    _run(link, clock, RECONNECT_GRACE_S + 0.2)
    assert link.settled()


def test_an_execution_gap_longer_than_the_lease_share_is_a_disturbance():
    link, info, clock = _link(lease_s=1.0)
    _run(link, clock, 3.0)
    clock.t += 0.4  # frozen less than 0.75 of the lease: nothing can have closed
    assert link.settled() and link.gaps == 0
    clock.t += 3.0  # SIGSTOP for 3 s: both sides' leases expired
    assert not link.settled() and link.gaps == 1
    _run(link, clock, RECONNECT_GRACE_S + 0.2)
    assert link.settled()
    slow, _, slow_clock = _link(lease_s=10.0)  # a crowded run's 10 s lease
    _run(slow, slow_clock, 3.0)
    slow_clock.t += 3.0
    assert slow.settled() and slow.gaps == 0


class _Watcher:
    """The part of `LivelinessWatcher` SupervisorWatch reads, fed by hand."""

    def __init__(self) -> None:
        self.alive: set[str] = set()
        self.events: list[LivelinessEvent] = []

    def poll(self) -> list[LivelinessEvent]:
        return []

    def put(self, car: str, alive: bool, t: float) -> None:
        self.events.append(LivelinessEvent(car, alive, t, t))
        (self.alive.add if alive else self.alive.discard)(car)

    def last_event(self, car_id: str, alive: bool | None = None) -> LivelinessEvent | None:
        for ev in reversed(self.events):
            if ev.car_id == car_id and (alive is None or ev.alive == alive):
                return ev
        return None


def _supervised():
    link, info, clock = _link()
    watcher = _Watcher()
    sup = SupervisorWatch(watcher, link, "__launcher__", seen_timeout_s=10.0, mono_fn=clock)
    watcher.put("__launcher__", True, clock.t)
    _run(link, clock, 3.0)
    return sup, watcher, link, info, clock


def _verdicts(sup: SupervisorWatch, link: BusLink, clock: _Clock, seconds: float) -> set:
    out = set()
    end = clock.t + seconds
    while clock.t < end:
        clock.t += 0.1
        link.connected()
        out.add(sup.verdict())
    return out


def test_a_frozen_process_whose_launcher_token_comes_back_does_not_stop():
    sup, watcher, link, info, clock = _supervised()
    clock.t += 3.0  # frozen; on SIGCONT: the transport closes, every remote token vanishes,
    info.fire(opened=False)
    watcher.put("__launcher__", False, clock.t)
    assert sup.verdict() is None  # the check runs before the reconnection
    clock.t += 0.02
    info.fire(opened=True)  # reconnected within milliseconds: connected() says True again
    assert _verdicts(sup, link, clock, 0.3) == {None}
    watcher.put("__launcher__", True, clock.t)  # the liveliness history comes back
    assert _verdicts(sup, link, clock, 10.0) == {None}


def test_a_token_lost_while_the_link_looked_fine_is_not_taken_for_a_dead_launcher_at_once():
    # The DELETE is delivered, the transport event not (yet): the grace on the token decides.
    sup, watcher, link, info, clock = _supervised()
    watcher.put("__launcher__", False, clock.t)
    assert _verdicts(sup, link, clock, RECONNECT_GRACE_S - 0.2) == {None}
    watcher.put("__launcher__", True, clock.t)
    assert _verdicts(sup, link, clock, 10.0) == {None}


def test_a_launcher_that_really_died_is_gone_after_the_grace():
    sup, watcher, link, info, clock = _supervised()
    t_dead = clock.t
    info.fire(opened=False)  # the launcher hosted the router: its transport closes too
    watcher.put("__launcher__", False, clock.t)
    verdicts = []
    while clock.t < t_dead + 10.0:
        clock.t += 0.1
        link.connected()
        verdicts.append((clock.t - t_dead, sup.verdict()))
    first_gone = next(t for t, v in verdicts if v == "gone")
    assert RECONNECT_GRACE_S < first_gone < RECONNECT_GRACE_S + 0.5
    assert all(v is None for t, v in verdicts if t < RECONNECT_GRACE_S)


def test_a_launcher_never_seen_counts_as_gone_after_the_seen_timeout():
    link, info, clock = _link()
    watcher = _Watcher()
    sup = SupervisorWatch(watcher, link, "__launcher__", seen_timeout_s=10.0, mono_fn=clock)
    assert _verdicts(sup, link, clock, 9.5) == {None}
    assert "never seen" in _verdicts(sup, link, clock, 1.0)


# ------------------------------------------------------------- a real router, frozen
def _wait(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_a_real_link_lost_and_restored_between_two_checks_is_seen(tmp_path):
    from bus.config import BusSettings
    from bus.session import open_session

    router = subprocess.Popen(
        [sys.executable, "-m", "formation", "router", "--listen", "tcp/127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True)
    try:
        line = router.stdout.readline().decode()
        assert "listening on" in line, line
        endpoint = line.split("listening on ", 1)[1].strip()
        settings = BusSettings(mode="client", connect=[endpoint], lease_ms=1000)
        with open_session(settings) as session:
            link = BusLink(session, lease_s=1.0)
            assert link.connected()
            os.kill(router.pid, signal.SIGSTOP)  # the router's lease and ours expire
            time.sleep(2.5)
            os.kill(router.pid, signal.SIGCONT)
            # the link closes, then comes back: watched without asking the BusLink
            _wait(lambda: not session.info.routers_zid(), 10.0, "the link to close")
            _wait(lambda: bool(session.info.routers_zid()), 10.0, "the link to come back")
            assert session.info.routers_zid(), "the client did not reconnect"
            assert link.connected()  # up before and after: only the events tell
            assert link.losses >= 1 and not link.settled()
            link.close()
    finally:
        if router.poll() is None:
            os.kill(router.pid, signal.SIGCONT)
            router.send_signal(signal.SIGINT)
            try:
                router.wait(timeout=10)
            except subprocess.TimeoutExpired:
                router.kill()
                router.wait()
