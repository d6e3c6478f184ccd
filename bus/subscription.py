"""Pose subscription drained once per control tick, receive-side impairment, ground-truth link log.

Zenoh hands samples to a FIFO channel (`zenoh.handlers.FifoChannel(N)`); no Python callback runs
on Zenoh's thread, so a slow control tick never stalls the session and a CPU-bound loop is not
delayed by GIL hand-offs (measured: callbacks cost 3-5 ms p50 under a busy main thread). The
control loop calls `PoseSubscriber.drain(now_s)` once per tick; it empties the channel with
`try_recv()` (never blocks), decodes each payload (`decode_pose`, never raises: rejections are
counted by reason), stamps ``t_arrival_s = now_s``, applies the link impairment
(`LinkImpairment.decide(t_arrival_s, seq)` -> delays; `ReleaseQueue` holds each copy until
``t_arrival_s + delay``) and returns the copies due at ``now_s``.

Only this file owns the per-link ground-truth log: one row per sample taken from the channel
(``seq, t_source_s, t_arrival_s, injected_delay_s, t_receive_s, dropped, duplicate``, the links
table of docs/architecture.md; a duplicated sample has a second row with ``duplicate = 1``). Rows
are written when a copy is released or dropped; `take_log()` returns them and clears the buffer so
memory stays bounded in long runs.

FIFO overflow, measured with Zenoh 1.10.2 (tests/test_bus_integration.py): a full channel does
not drop; it holds up the session's delivery thread, so *every* subscriber of that session stalls
until the channel is drained, and the backlog waits upstream (a long stall ends in losses at the
publisher's DROP congestion control). Hence: drain every subscription every tick and size
``fifo_capacity`` for the longest gap between polls (`fifo_capacity_for(rate_hz, max_gap_s)`).
Detection: `PoseCounters.fifo_full_drains` (drains that found the channel full) and
`PoseCounters.seq_gaps` (sequence numbers skipped, whatever lost them; a restarted publisher's
jump counts too). The advanced subscriber's miss listener was not used: it is an unstable API and
the sequence numbers in the payload already give the same information.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
import zenoh
from pydantic import BaseModel

from bus.closing import Closing
from bus.encodings import POSE, encoding
from bus.impairment import LinkImpairment, ReleaseQueue
from bus.messages import PoseSample, Rejection, RejectionCounter, decode, decode_pose, encode
from bus.session import undeclare_quietly, wait_until
from linklog import LinkLog

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)


class Clock(Protocol):
    """Anything with ``now() -> float`` (run-clock seconds), e.g. `bus.clock.RunClock`."""

    def now(self) -> float: ...


def fifo_capacity_for(rate_hz: float, max_gap_s: float, margin: float = 2.0) -> int:
    """FIFO slots for a stream at `rate_hz` (Hz) polled at least every `max_gap_s` (s).

    ``ceil(rate_hz * max_gap_s * margin)``, at least 16.
    """
    if not rate_hz > 0 or not max_gap_s > 0 or not margin >= 1:
        raise ValueError(
            f"rate_hz ({rate_hz}) and max_gap_s ({max_gap_s}) must be > 0, margin ({margin}) >= 1"
        )
    return max(16, math.ceil(rate_hz * max_gap_s * margin))


@dataclass(frozen=True, slots=True)
class ReceivedPose:
    """One delivered copy of a pose sample.

    Attributes
    ----------
    seq : publisher's sequence number.
    t_source_s : run-clock time (s) the publisher stamped (the measurement time).
    t_arrival_s : run-clock time (s) the control loop took it from the bus (before impairment).
    injected_delay_s : impairment delay (s) of this copy (0 without impairment).
    t_receive_s : run-clock time (s) it was released to the caller (>= t_arrival + delay).
    duplicate : True for the second copy of a duplicated sample.
    pose : the decoded message.
    """

    seq: int
    t_source_s: float
    t_arrival_s: float
    injected_delay_s: float
    t_receive_s: float
    duplicate: bool
    pose: PoseSample

    @property
    def x_m(self) -> float:
        """Measured x position (m)."""
        return float(self.pose.x_m)

    @property
    def y_m(self) -> float:
        """Measured y position (m)."""
        return float(self.pose.y_m)


@dataclass(slots=True)
class PoseCounters:
    """Counters of one pose subscription (cumulative since creation)."""

    received: int = 0  # samples taken from the channel (decoded or not)
    accepted: int = 0  # decoded, passed to the impairment
    rejected: dict[str, int] = field(default_factory=dict)  # by decode_pose reason
    dropped_by_impairment: int = 0
    duplicated_by_impairment: int = 0
    released: int = 0  # copies returned by drain()
    seq_gaps: int = 0  # sequence numbers skipped (lost upstream or in a full FIFO)
    seq_backwards: int = 0  # sequence numbers <= the highest seen (reordered, repeated, restart)
    fifo_full_drains: int = 0  # drains that found as many samples as the FIFO holds
    max_drained: int = 0  # most samples taken in one drain

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly copy."""
        return {
            "received": self.received,
            "accepted": self.accepted,
            "rejected": dict(self.rejected),
            "dropped_by_impairment": self.dropped_by_impairment,
            "duplicated_by_impairment": self.duplicated_by_impairment,
            "released": self.released,
            "seq_gaps": self.seq_gaps,
            "seq_backwards": self.seq_backwards,
            "fifo_full_drains": self.fifo_full_drains,
            "max_drained": self.max_drained,
        }


class PoseSubscriber(Closing):
    """Pose samples of one car, on a FIFO channel drained once per control tick.

    Parameters
    ----------
    session : an open Zenoh session.
    key : the pose key of the car to follow (`RunKeys.pose(car_id)`).
    expected_car_id : samples claiming another car are rejected (``decode_pose``).
    clock : run clock; used by `drain()` when no time is given.
    impairment : receive-side link impairment; None: every sample delivered once, no delay.
    fifo_capacity : channel slots; see `fifo_capacity_for`.
    max_age_s : samples whose source time is older than ``now - max_age_s`` are rejected
        (inf: no limit).
    max_future_s : samples whose source time is later than ``now + max_future_s`` are rejected.
    log : keep the ground-truth link log (call `take_log()` regularly).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        expected_car_id: str,
        clock: Clock | None = None,
        impairment: LinkImpairment | None = None,
        fifo_capacity: int = 1024,
        max_age_s: float = math.inf,
        max_future_s: float = 1.0,
        log: bool = True,
    ) -> None:
        if not isinstance(fifo_capacity, int) or fifo_capacity < 1:
            raise ValueError(f"fifo_capacity must be a positive int, got {fifo_capacity!r}")
        if not max_age_s > 0 or not max_future_s >= 0:
            raise ValueError(
                f"max_age_s ({max_age_s}) must be > 0 and max_future_s ({max_future_s}) >= 0"
            )
        if not expected_car_id:
            raise ValueError("expected_car_id must be a non-empty string")
        self.key = str(key)
        self.expected_car_id = expected_car_id
        self.clock = clock
        self.impairment = impairment
        self.fifo_capacity = fifo_capacity
        self.max_age_s = float(max_age_s)
        self.max_future_s = float(max_future_s)
        self.counters = PoseCounters()
        self.rejections = RejectionCounter(name=self.key)  # rate-limited warning log
        self._log_enabled = log
        self._log = LinkLog()
        self._queue = ReleaseQueue()
        self._last_seq: int | None = None
        self._last_inc: int | None = None  # incarnation of the last admitted sample
        self._subscriber = session.declare_subscriber(
            self.key, zenoh.handlers.FifoChannel(fifo_capacity)
        )

    # ----------------------------------------------------------------- per tick

    def drain(
        self, now_s: float | None = None, arrival_s: float | None = None
    ) -> list[ReceivedPose]:
        """Take every waiting sample (non-blocking) and return the copies due at `now_s`.

        Parameters
        ----------
        now_s : run-clock time (s) of this tick; default ``clock.now()``.
        arrival_s : the arrival stamp (s) of the samples taken now (default `now_s`). A control
            loop that runs a tick late passes its tick time as `now_s` and the actual time as
            `arrival_s`: a sample that arrived after the tick's own time waits for a later tick
            (each copy is released once ``max(arrival, now) + delay <= now_s`` of a tick).

        Returns
        -------
        list of ReceivedPose, in release order (arrival order without impairment).
        """
        if now_s is None:
            if self.clock is None:
                raise ValueError("drain() needs now_s when the subscriber has no clock")
            now_s = self.clock.now()
        t_arr = now_s if arrival_s is None else float(arrival_s)
        c = self.counters
        t_min = None if math.isinf(self.max_age_s) else now_s - self.max_age_s
        t_max = now_s + self.max_future_s
        taken = 0
        out: list[ReceivedPose] = []
        try_recv = self._subscriber.try_recv
        while True:
            sample = try_recv()
            if sample is None:
                break
            taken += 1
            result = decode_pose(
                sample.payload.to_bytes(), self.expected_car_id, t_min, t_max
            )
            if isinstance(result, Rejection):
                reason = str(result.reason)
                c.rejected[reason] = c.rejected.get(reason, 0) + 1
                self.rejections.add(result)
                continue
            self._admit(result, t_arr, out, now_s)
        c.received += taken
        if taken > c.max_drained:
            c.max_drained = taken
        if taken >= self.fifo_capacity:
            c.fifo_full_drains += 1
        if len(self._queue):
            for copy in self._queue.pop_due(now_s):
                out.append(self._release(copy, now_s))
        return out

    def _admit(
        self, pose: PoseSample, now_s: float, out: list[ReceivedPose], tick_s: float
    ) -> None:
        c = self.counters
        c.accepted += 1
        seq = int(pose.seq)
        if pose.incarnation != self._last_inc:  # a restarted publisher counts from its own seq
            self._last_inc = pose.incarnation
            self._last_seq = None
        last = self._last_seq
        if last is None or seq > last:
            if last is not None and seq > last + 1:
                c.seq_gaps += seq - last - 1
            self._last_seq = seq
        else:
            c.seq_backwards += 1
        t_source = float(pose.t_source_s)
        if self.impairment is None and now_s > tick_s:  # arrived after this tick's time
            self._queue.push(now_s, (pose, now_s, 0.0, False))
            return
        if self.impairment is None:
            copy = ReceivedPose(seq, t_source, now_s, 0.0, tick_s, False, pose)
            c.released += 1
            if self._log_enabled:
                self._log.add(seq, t_source, now_s, 0.0, tick_s, False, False)
            out.append(copy)
            return
        delays = self.impairment.decide(now_s, seq)
        if not delays:
            c.dropped_by_impairment += 1
            if self._log_enabled:
                self._log.add(seq, t_source, now_s, math.nan, math.nan, True, False)
            return
        if len(delays) > 1:
            c.duplicated_by_impairment += len(delays) - 1
        for i, delay in enumerate(delays):
            self._queue.push(now_s + delay, (pose, now_s, float(delay), i > 0))

    def _release(self, copy: tuple[PoseSample, float, float, bool], now_s: float) -> ReceivedPose:
        pose, t_arrival, delay, duplicate = copy
        seq = int(pose.seq)
        t_source = float(pose.t_source_s)
        self.counters.released += 1
        if self._log_enabled:
            self._log.add(seq, t_source, t_arrival, delay, now_s, False, duplicate)
        return ReceivedPose(seq, t_source, t_arrival, delay, now_s, duplicate, pose)

    # ----------------------------------------------------------------- bookkeeping

    @property
    def pending(self) -> int:
        """Copies held by the impairment, not yet released."""
        return len(self._queue)

    def take_log(self, final: bool = False) -> dict[str, np.ndarray]:
        """Return the link-log rows written since the last call (columns `LINK_COLUMNS`), clear.

        With ``final=True`` the copies still held are emptied into the log too, with
        ``t_receive_s`` NaN (never released; not dropped by the impairment).
        """
        if final:
            for pose, t_arrival, delay, duplicate in self._queue.pop_due(math.inf):
                self._log.add(
                    int(pose.seq), float(pose.t_source_s), t_arrival, delay, math.nan, False,
                    duplicate,
                )
        return self._log.take()

    def close(self) -> None:
        """Undeclare the subscriber (the session stays open). Idempotent."""
        sub, self._subscriber = self._subscriber, None  # type: ignore[assignment]  # closed
        undeclare_quietly(sub)


class PosePublisher(Closing):
    """Publishes one car's pose samples: express (no batching), congestion control DROP.

    A real-time stream prefers a lost sample to a `put()` that stalls behind a slow receiver
    (measured: BLOCK can stall); express sends each sample at once instead of batching.
    """

    def __init__(self, session: zenoh.Session, key: str, express: bool = True) -> None:
        self.key = str(key)
        self._publisher = session.declare_publisher(
            self.key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=express,
            encoding=encoding(POSE),
        )
        self.sent = 0

    def put(self, sample: PoseSample) -> None:
        """Encode (msgpack) and publish `sample`."""
        self._publisher.put(encode(sample))
        self.sent += 1

    def has_subscribers(self) -> bool:
        """True when at least one matching subscriber is known."""
        # zenoh's stub types matching_status as bool; it returns a MatchingStatus
        # zenoh's stub types it bool; it is a MatchingStatus:
        return bool(self._publisher.matching_status.matching)  # type: ignore[attr-defined]

    def wait_for_subscribers(self, timeout_s: float, poll_s: float = 0.005) -> bool:
        """Wait up to `timeout_s` (s) for a matching subscriber; True when one is there.

        A sample published before a subscription has propagated is lost.
        """
        return wait_until(self.has_subscribers, timeout_s, poll_s)

    def close(self) -> None:
        """Undeclare the publisher. Idempotent."""
        pub, self._publisher = self._publisher, None  # type: ignore[assignment]  # closed
        undeclare_quietly(pub)


# --------------------------------------------------------------------------- generic messages


@dataclass(frozen=True, slots=True)
class Received(Generic[T]):
    """A decoded message with the key it came on."""

    key: str
    message: T


class MessageSubscriber(Generic[M]):
    """Messages of one model on a key expression (wildcards allowed), drained without blocking.

    Parameters
    ----------
    session : an open Zenoh session.
    key_expr : key or pattern (``RunKeys.status_all()``, ``RunKeys.control()``, ...).
    model : the message class (`Control`); decoded with
        `bus.messages.decode`, which never raises; rejections are counted (`rejections`).
    fifo_capacity : channel slots.
    """

    def __init__(
        self, session: zenoh.Session, key_expr: str, model: type[M], fifo_capacity: int = 256
    ) -> None:
        if not isinstance(fifo_capacity, int) or fifo_capacity < 1:
            raise ValueError(f"fifo_capacity must be a positive int, got {fifo_capacity!r}")
        self.key_expr = str(key_expr)
        self.model = model
        self.fifo_capacity = fifo_capacity
        self.received = 0
        self.rejections = RejectionCounter(name=self.key_expr)
        self._subscriber = session.declare_subscriber(
            self.key_expr, zenoh.handlers.FifoChannel(fifo_capacity)
        )

    def drain(self, limit: int | None = None) -> list[Received[M]]:
        """Every waiting message (at most `limit`), oldest first; never blocks."""
        out: list[Received[M]] = []
        while limit is None or len(out) < limit:
            sample = self._subscriber.try_recv()
            if sample is None:
                break
            self.received += 1
            msg = decode(sample.payload.to_bytes(), self.model)
            if isinstance(msg, Rejection):
                self.rejections.add(msg)
                continue
            out.append(Received(str(sample.key_expr), msg))
        return out

    def recv(self, timeout_s: float, poll_s: float = 0.002) -> Received[M] | None:
        """Wait up to `timeout_s` (s) for one message (for launchers and tests, not loops)."""
        got: list[Received[M]] = []

        def arrived() -> bool:
            got.extend(self.drain(limit=1))
            return bool(got)

        return got[0] if wait_until(arrived, timeout_s, poll_s) else None

    def close(self) -> None:
        """Undeclare the subscriber. Idempotent."""
        sub, self._subscriber = self._subscriber, None  # type: ignore[assignment]  # closed
        undeclare_quietly(sub)

