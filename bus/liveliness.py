"""Liveliness: each car process holds a token; watchers see cars appear (PUT) and vanish (DELETE).

A crashed process (SIGKILL) is seen within milliseconds (the kernel closes its sockets); a hung
one (SIGSTOP) only when its transport lease expires: about 0.9 s with the project's default
``lease_ms = 1000, keep_alive = 4`` (`bus.config`), 8 s with Zenoh's default. The watcher's
callback only appends ``(kind, key, time)`` to a deque (no work on Zenoh's thread, exact event
times); `LivelinessWatcher.poll()` turns them into state without blocking.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol

import zenoh

from bus.closing import Closing
from bus.session import undeclare_quietly, wait_until

_log = logging.getLogger("formation.car")


class LivelinessKeys(Protocol):
    """The part of `bus.keys.RunKeys` this module uses."""

    def liveliness(self, car_id: str) -> str: ...

    def liveliness_all(self) -> str: ...


def declare_car_token(
    session: zenoh.Session, keys: LivelinessKeys, car_id: str
) -> zenoh.LivelinessToken:
    """Declare the liveliness token of `car_id`; undeclare it (or close the session) to leave."""
    if not car_id:
        raise ValueError("car_id must be a non-empty string")
    return session.liveliness().declare_token(keys.liveliness(car_id))


@dataclass(frozen=True, slots=True)
class LivelinessEvent:
    """A car appeared (``alive=True``) or vanished.

    Attributes
    ----------
    car_id : the car.
    alive : True on PUT (token present), False on DELETE (token gone: undeclared, crashed, hung).
    t_monotonic_s : `time.monotonic()` (s) when Zenoh delivered the event to this process.
    t_unix_s : `time.time()` (s) at the same moment.
    """

    car_id: str
    alive: bool
    t_monotonic_s: float
    t_unix_s: float


class LivelinessWatcher(Closing):
    """Tracks which cars of a run hold a liveliness token.

    Parameters
    ----------
    session : an open Zenoh session.
    keys : the run's key space (`RunKeys`); the watcher subscribes to ``keys.liveliness_all()``.
    history : also report tokens that existed before the watcher was declared.

    `poll()` applies pending events and returns them; `alive` is the current set; `wait_for`
    and `wait_gone` poll with a deadline (for launchers and tests; a control loop calls `poll()`).
    """

    def __init__(
        self, session: zenoh.Session, keys: LivelinessKeys, history: bool = True
    ) -> None:
        self._keys = keys
        self._pattern = keys.liveliness_all()
        # "<prefix>*" or "<prefix>**": a car's id is what follows the prefix.
        self._prefix = self._pattern.rstrip("*") if self._pattern.endswith("*") else ""
        self._pending: collections.deque[tuple[bool, str, float, float]] = collections.deque()
        self._alive: dict[str, float] = {}
        self._lock = threading.Lock()
        self.events: list[LivelinessEvent] = []

        pending = self._pending

        def _on_sample(sample: zenoh.Sample) -> None:
            # No work on Zenoh's thread: record and return.
            pending.append(
                (sample.kind == zenoh.SampleKind.PUT, str(sample.key_expr),
                 time.monotonic(), time.time())
            )

        self._subscriber = session.liveliness().declare_subscriber(
            self._pattern, _on_sample, history=history
        )

    def _car_id(self, key: str) -> str:
        if self._prefix and key.startswith(self._prefix):
            return key[len(self._prefix):]
        return key.rsplit("/", 1)[-1]

    def poll(self) -> list[LivelinessEvent]:
        """Apply the events received since the last call and return them (never blocks)."""
        if not self._pending:  # the control loop's every tick: no lock, no list
            return []
        out: list[LivelinessEvent] = []
        with self._lock:
            while self._pending:
                alive, key, t_mono, t_unix = self._pending.popleft()
                event = LivelinessEvent(self._car_id(key), alive, t_mono, t_unix)
                if alive:
                    self._alive[event.car_id] = t_mono
                else:
                    self._alive.pop(event.car_id, None)
                out.append(event)
            self.events.extend(out)
        return out

    @property
    def alive(self) -> frozenset[str]:
        """Cars holding a token, as of the last `poll()`."""
        return frozenset(self._alive)

    def last_event(self, car_id: str, alive: bool | None = None) -> LivelinessEvent | None:
        """The newest event of `car_id` polled so far (of the given kind when `alive` is set)."""
        for event in reversed(self.events):
            if event.car_id == car_id and (alive is None or event.alive == alive):
                return event
        return None

    def wait_for(self, cars: Iterable[str], timeout_s: float, poll_s: float = 0.002) -> bool:
        """Wait up to `timeout_s` (s) until every car in `cars` is alive; True if they are."""
        wanted = frozenset(cars)
        return self._wait(lambda: wanted <= self._alive.keys(), timeout_s, poll_s)

    def wait_gone(self, cars: Iterable[str], timeout_s: float, poll_s: float = 0.002) -> bool:
        """Wait up to `timeout_s` (s) until no car in `cars` is alive; True if none is."""
        wanted = frozenset(cars)
        return self._wait(lambda: not (wanted & self._alive.keys()), timeout_s, poll_s)

    def _wait(self, done: Callable[[], bool], timeout_s: float, poll_s: float) -> bool:
        def polled() -> bool:
            self.poll()
            return done()

        return wait_until(polled, timeout_s, poll_s)

    def close(self) -> None:
        """Undeclare the liveliness subscriber. Idempotent."""
        sub, self._subscriber = self._subscriber, None  # type: ignore[assignment]  # closed
        undeclare_quietly(sub)


class PredecessorWatch:
    """The liveliness of one car's predecessor, checked by the control loop every tick.

    Shares a `LivelinessWatcher` (the supervisor check polls it too): it looks at the events
    appended since its last call, whoever polled them, in order. A DELETE of the predecessor
    (its process was killed, or this car lost its router: every token vanishes then) and a PUT
    (it is back: restarted, or the router returned) go to the car (`predecessor_alive`), logged.

    Detection latency: Zenoh delivers a SIGKILLed peer's DELETE when the kernel closes its
    socket (1.5-3 ms on loopback, peer mode with a direct link); a hung process's only when its
    transport lease expires (``lease_ms``, ~0.9 s by default). The control loop sees the event
    at its next tick (+ one control period at most).
    """

    def __init__(self, watcher: LivelinessWatcher, pred_id: str, proc: Any) -> None:
        self._watcher = watcher
        self._pred = pred_id
        self._proc = proc  # the car process: car, car_id, epoch_unix_s, t_last
        self._seen = len(watcher.events)
        self.lost_events = 0

    def check(self) -> None:
        """Poll the watcher and hand over the predecessor's new events (never blocks)."""
        w = self._watcher
        w.poll()
        events = w.events
        n = len(events)
        if n == self._seen:
            return
        new, self._seen = events[self._seen:n], n
        for ev in new:
            if ev.car_id == self._pred:
                if not ev.alive:
                    self.lost_events += 1
                self._on_change(ev.alive, ev)

    def _on_change(self, alive: bool, ev: LivelinessEvent) -> None:
        """Tell the car (``Car.predecessor_alive``) and log the event with its run-clock time."""
        p = self._proc
        p.car.predecessor_alive(alive)
        t_ev = ev.t_unix_s - p.epoch_unix_s if math.isfinite(p.epoch_unix_s) else math.nan
        what = "back (token declared)" if alive else "lost (token gone): resting now"
        (_log.info if alive else _log.warning)(
            "car %s: predecessor %s %s; event at t = %.4f s, tick t = %.4f s", p.car_id,
            self._pred, what, t_ev, p.t_last)


RECONNECT_GRACE_S = 2.0  # after a disturbance, how long tokens may take to be seen again, s
DISCONNECTED_MAX_S = 30.0  # a process cut off from every router and peer this long gives up, s
FINAL_SETTLE_S = 5.0  # a final flush after a loss waits this long at most for the link, s
GAP_LEASE_SHARE = 0.75  # checks further apart than this share of the lease: an execution gap


class BusLink:
    """Whether this session reaches anything (a router or a peer), and whether it was disturbed.

    A client whose router died sees every token vanish at once (DELETE for each). That says
    nothing about the processes behind them: a supervised process must not take it for its
    launcher's death, and a recorder must not take it for its cars' crash.

    A *disturbance* is anything after which the liveliness tokens this session sees may be wrong
    for a while:

    - a transport of this session closed (Zenoh's transport events, recorded on Zenoh's thread
      as they happen, so a link lost and re-established between two checks is still seen), and
      the transport that opens after it;
    - a gap in this process's own execution: two checks more than ``GAP_LEASE_SHARE`` of the
      transport lease apart (the process was frozen, SIGSTOP, or starved of CPU: a peer that
      heard its last keep-alive a quarter lease before the gap closes the link at the lease).

    `settled()` is True when the session is connected and nothing disturbed it for
    ``RECONNECT_GRACE_S`` (the liveliness history comes back as PUTs within it); `gave_up()` is
    True once cut off for ``DISCONNECTED_MAX_S``. `disturbed_at` is the monotonic time (s) of the
    newest disturbance. (What a lost link took with it is put again by whoever needs it
    delivered: telemetry through the recorder's receipts, `formation.process.delivery`.)

    Parameters
    ----------
    session : an open Zenoh session (``session.info`` is all this uses).
    lease_s : the session's transport lease (``bus.config.BusSettings.lease_ms`` / 1000), s.
    mono_fn : the monotonic clock, s.
    """

    def __init__(self, session: zenoh.Session, lease_s: float = 1.0,
                 mono_fn: Callable[[], float] = time.monotonic) -> None:
        self._info = session.info
        self._mono = mono_fn
        self._gap_s = GAP_LEASE_SHARE * float(lease_s)
        self._down_since: float | None = None
        self._up_since = -math.inf
        self.losses = 0  # times the session was seen cut off or a transport of it closed
        self.gaps = 0  # gaps in this process's own execution longer than gap_s
        self.disturbed_at = -math.inf
        self._last_check: float | None = None
        self._transport_events: collections.deque[tuple[bool, float]] = collections.deque()
        events, mono = self._transport_events, mono_fn

        def _on_transport(event: Any) -> None:
            # No work on Zenoh's thread: record and return.
            events.append((event.kind == zenoh.SampleKind.PUT, mono()))

        declare = getattr(self._info, "declare_transport_events_listener", None)
        self._listener = declare(_on_transport, history=False) if declare is not None else None

    def _check(self) -> float:
        """Apply the transport events and the execution gap since the last check; now (s)."""
        now = self._mono()
        last, self._last_check = self._last_check, now
        if last is not None and now - last > self._gap_s:
            self.gaps += 1
            self.disturbed_at = max(self.disturbed_at, now)
        events = self._transport_events
        while events:
            opened, t = events.popleft()
            if not opened:
                self.losses += 1
                self.disturbed_at = max(self.disturbed_at, t)
            elif t - self.disturbed_at < DISCONNECTED_MAX_S:  # a reconnection: grace from here
                self.disturbed_at = max(self.disturbed_at, t)
        return now

    def connected(self) -> bool:
        """True while a router or a peer is connected (applies the disturbances seen)."""
        now = self._check()
        up = bool(self._info.routers_zid()) or bool(self._info.peers_zid())
        if not up and self._down_since is None:
            self._down_since = now
            self.losses += 1
            self.disturbed_at = max(self.disturbed_at, now)
        elif up and self._down_since is not None:
            self._down_since, self._up_since = None, now
        return up

    def settled(self) -> bool:
        """Connected, and not disturbed for ``RECONNECT_GRACE_S``."""
        if not self.connected():
            return False
        return self._mono() - max(self._up_since, self.disturbed_at) > RECONNECT_GRACE_S

    def wait_settled(self, timeout_s: float = FINAL_SETTLE_S, poll_s: float = 0.02) -> bool:
        """After a disturbance, wait (at most timeout_s, s) until `settled`; True if it is. A
        final flush waits: its chunks would be lost on a link that is down or whose routes are
        not back yet. A link never disturbed returns at once (True)."""
        self._check()
        if self.disturbed_at == -math.inf:
            return True
        return wait_until(self.settled, timeout_s, poll_s)

    def gave_up(self) -> bool:
        """Cut off for longer than DISCONNECTED_MAX_S."""
        self.connected()
        return (self._down_since is not None
                and self._mono() - self._down_since > DISCONNECTED_MAX_S)

    def close(self) -> None:
        """Undeclare the transport events listener. Idempotent."""
        listener, self._listener = self._listener, None
        undeclare_quietly(listener)


class SupervisorWatch:
    """Whether a supervised process's launcher is gone, judged robustly after disturbances.

    A launcher's token can vanish from this session's view without the launcher dying: this
    session's link was lost (the router died, or this process was frozen or starved for longer
    than its lease, and the link closed on either side). So the launcher counts as *gone* only
    when all of these hold:

    - its token is absent now and its DELETE was seen;
    - the session is `BusLink.settled`: connected and undisturbed for ``RECONNECT_GRACE_S``
      (a reconnection brings the token back as a PUT well within that);
    - the token has stayed absent for ``grace_s`` since its DELETE.

    A launcher never seen at all counts as gone ``seen_timeout_s`` after this watch was made;
    a session cut off from every router and peer for ``DISCONNECTED_MAX_S`` gives up too.
    """

    def __init__(self, watcher: LivelinessWatcher, link: BusLink, launcher_id: str,
                 seen_timeout_s: float, grace_s: float = RECONNECT_GRACE_S,
                 mono_fn: Callable[[], float] = time.monotonic) -> None:
        self._watcher = watcher
        self._link = link
        self._id = launcher_id
        self._seen_timeout_s = float(seen_timeout_s)
        self._grace_s = float(grace_s)
        self._mono = mono_fn
        self._t_created = mono_fn()

    def verdict(self) -> str | None:
        """None while the launcher is (or may still be) there; else why it counts as gone:
        ``"gone"``, ``"never seen"`` or ``"cut off"``."""
        w = self._watcher
        w.poll()
        if self._id in w.alive:
            return None
        link = self._link
        if not link.settled():
            return "cut off" if link.gave_up() else None
        now = self._mono()
        lost = w.last_event(self._id, alive=False)
        if lost is not None:
            return "gone" if now - lost.t_monotonic_s > self._grace_s else None
        if w.last_event(self._id, alive=True) is None and (
                now - self._t_created > self._seen_timeout_s):
            return "never seen"
        return None
