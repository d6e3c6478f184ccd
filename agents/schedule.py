"""The event schedule of a simulated run and its links: one owner for the harness and the
virtual clock (``agents/harness.py``, ``formation/process/virtual_clock.py``), which must agree bit
for bit.

Schedule (control period dt = 1 / control_rate_hz, ticks t_k = k dt, k = 0..N-1,
N = round(duration_s * control_rate_hz)):

- Pre-roll: publish instants t_j = j / publish_rate_hz for j = ceil(-preroll_s f_pub) .. -1
  (the first one >= -preroll_s); at each, every car takes its deliveries, then publishes its
  measured pre-roll position. Then every car starts at t = 0.
- Ticks: at t_k every car takes its deliveries, ticks and, when a publish instant is due
  (j / f_pub <= t_k + :data:`PUB_TOL_S`), publishes the tick's own measurement with
  t_source = t_k. A publish instant is so served by the first tick at or after it; on a tick
  grid that contains the publish grid the instants are exact.
- Links (:class:`LinkQueue`): each published sample goes through the link (src, dst); a copy
  with delay d is due at t_source + d and is handed to the follower at the first event time t
  with due <= t + :data:`DUE_TOL_S`, in (due, send order) order, with t_receive_s = the due
  time. The link table (``linklog``) has one row per copy, in send order.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agents.config import TimingConfig
from agents.delayed_reference import PositionSample
from linklog import LinkLog

DUE_TOL_S = 1e-12  # a copy due at d is delivered at event time t when d <= t + this, s
PUB_TOL_S = 1e-9  # publish instant j / f_pub is due at tick t when j / f_pub <= t + this, s


def next_publish_index(t_s: float, f_pub: float) -> int:
    """Index of the first publish instant after the one served at tick time ``t_s`` (s)."""
    return int(math.floor(t_s * f_pub + PUB_TOL_S)) + 1


@dataclass(frozen=True, slots=True)
class Schedule:
    """The event times of one run (see the module docstring).

    Attributes
    ----------
    f_pub : publish rate, Hz.
    dt : control period, s.
    n_ticks : number of control ticks.
    j0 : index of the first pre-roll publish instant (<= 0).
    """

    f_pub: float
    dt: float
    n_ticks: int
    j0: int

    @classmethod
    def of(cls, timing: TimingConfig, preroll_s: float) -> Schedule:
        """The schedule of ``timing`` with a pre-roll of ``preroll_s`` (s, >= 0)."""
        f_pub = float(timing.publish_rate_hz)
        return cls(
            f_pub=f_pub,
            dt=1.0 / float(timing.control_rate_hz),
            n_ticks=int(round(timing.duration_s * timing.control_rate_hz)),
            j0=int(math.ceil(-preroll_s * f_pub - PUB_TOL_S)),
        )

    def preroll(self) -> Iterator[tuple[int, float]]:
        """The pre-roll publish instants: (j, t_j = j / f_pub), j = j0 .. -1."""
        for j in range(self.j0, 0):
            yield j, j / self.f_pub

    def ticks(self) -> Iterator[tuple[int, float, int | None]]:
        """(k, t_k, next_pub): ``next_pub`` is None when no publish instant is due at t_k, else
        the index of the next publish instant after the one t_k serves."""
        f_pub, dt = self.f_pub, self.dt
        next_pub = 0
        for k in range(self.n_ticks):
            t = k * dt
            if next_pub / f_pub <= t + PUB_TOL_S:
                next_pub = next_publish_index(t, f_pub)
                yield k, t, next_pub
            else:
                yield k, t, None


class Receiver(Protocol):
    """What takes delivered samples (``agents.car.Car``)."""

    def receive(self, sample: PositionSample) -> object: ...


class LinkQueue:
    """One directed link in simulated time: the copies in flight and the link table.

    Parameters
    ----------
    keep_latencies : also keep each delivered copy's latency (due - t_source, s) for
        :meth:`take_latencies`.
    """

    __slots__ = ("log", "_heap", "_count", "_latencies")

    def __init__(self, keep_latencies: bool = False) -> None:
        self.log = LinkLog()
        self._heap: list[tuple[float, int, PositionSample, int]] = []
        self._count = 0
        self._latencies: list[float] | None = [] if keep_latencies else None

    def send(self, seq: int, t_source_s: float, x_m: float, y_m: float,
             delays: Sequence[float], incarnation: int = 0) -> int:
        """Hand sample ``seq`` taken at ``t_source_s`` to the link, which decided ``delays`` (s;
        empty = dropped); return the number of copies in flight. ValueError on a bad delay.
        ``incarnation``: the publisher's (> 0 after a restart, ``agents/computer_faults.py``)."""
        inc = (incarnation,) if incarnation else ()
        if not delays:
            self.log.add(seq, t_source_s, t_source_s, math.nan, dropped=True)
            return 0
        for n, d in enumerate(delays):
            d = float(d)
            if not (math.isfinite(d) and d >= 0.0):
                raise ValueError(f"the link returned an invalid delay {d!r}")
            row = self.log.add(seq, t_source_s, t_source_s, d, duplicate=n > 0)
            due = t_source_s + d
            self._count += 1
            heapq.heappush(self._heap, (due, self._count,
                                        PositionSample(seq, t_source_s, due, x_m, y_m, *inc), row))
        return len(delays)

    def deliver(self, t_s: float, car: Receiver) -> int:
        """Hand every copy due by event time ``t_s`` (s) to ``car``; return how many."""
        heap, n = self._heap, 0
        lim = t_s + DUE_TOL_S
        while heap and heap[0][0] <= lim:
            due, _, sample, row = heapq.heappop(heap)
            car.receive(sample)
            self.log.received(row, due)
            if self._latencies is not None:
                self._latencies.append(due - sample.t_source_s)
            n += 1
        return n

    def clear(self) -> None:
        """Drop the copies in flight (a restarted receiver subscribes anew; their rows stay
        in the link table as sent, never received)."""
        self._heap.clear()

    def take_latencies(self) -> list[float]:
        """Latencies (s) of the copies delivered since the last call (``keep_latencies``)."""
        out = self._latencies
        if out is None:
            return []
        self._latencies = []
        return out

    def take_settled(self, final: bool = False) -> dict[str, np.ndarray]:
        """The link table's rows settled (dropped or delivered) since the last call, in order;
        every row when ``final``. A row after an unsettled one waits, so the order is kept."""
        return self.log.take_settled(final)


__all__ = ["DUE_TOL_S", "PUB_TOL_S", "LinkQueue", "Receiver", "Schedule", "next_publish_index"]
