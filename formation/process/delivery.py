"""Confirmed delivery of telemetry: a car keeps every chunk until the recorder's receipt names it.

Telemetry is put reliably, but Zenoh's reliability holds per link only: a chunk still in a
session's queue when its link closes (a router lost, a process frozen or starved for longer than
its lease) or when the session is closed at the end is gone. So delivery is confirmed end to
end:

- the recorder publishes, per car, a `formation.process.telemetry.Receipt`: the ranges of chunk
  sequence numbers it has received per table (cumulative, so only the newest receipt matters), and
  whether it has the car's final report. It sends one when something new arrived (at most every
  ``RECEIPT_S``) and, once a car's final report is in, every ``RECEIPT_FINAL_S``;
- the car's `DeliveryLedger` holds each chunk from the moment it was put until a receipt names
  it. A chunk that a receipt arriving ``RESEND_AFTER_S`` or more after its put still lacks is
  put again (at most once per ``RESEND_AFTER_S``); the recorder drops duplicates;
- at the end the car waits until a receipt confirms every chunk it made and its final report,
  then closes its session; it gives up after ``FINAL_CONFIRM_S`` (``STOP_CONFIRM_S`` after a stop
  request) in which the receipts confirmed nothing more.

The ledger is bounded (``LEDGER_MAX_BYTES``): with no recorder confirming anything the oldest
chunks are given up, counted in ``unconfirmed_dropped`` (and the recorder reports them missing).
"""

from __future__ import annotations

import bisect
import collections
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence

from formation.process.telemetry import TableName

RECEIPT_S = 0.5  # the recorder's receipts for a car at most this often while it runs, s
RECEIPT_FINAL_S = 0.25  # ... and this often once its final report is in, s
RESEND_AFTER_S = 2.0  # a chunk a receipt this much newer still lacks is put again, s
FINAL_CONFIRM_S = 15.0  # a car gives up its final confirmation after this long without progress, s
STOP_CONFIRM_S = 2.0  # ... after a stop request (signal, stop message, lost launcher), s
LEDGER_MAX_BYTES = 64 * 1024 * 1024  # unconfirmed chunks a car holds at most, bytes


class SeqRanges:
    """A set of non-negative integers kept as sorted half-open ranges [a, b).

    Adding the next number of a run (the usual case: chunks arrive in order) is O(1).
    """

    __slots__ = ("_starts", "_ends", "count")

    def __init__(self) -> None:
        self._starts: list[int] = []
        self._ends: list[int] = []
        self.count = 0

    @classmethod
    def from_ranges(cls, ranges: Iterable[Iterable[int]]) -> SeqRanges:
        """From ``[[a, b), ...]`` as `ranges` gives them (ValueError unless ascending,
        disjoint, not adjacent and 0 <= a < b)."""
        out = cls()
        for pair in ranges:
            a, b = (int(v) for v in pair)
            if not 0 <= a < b or (out._ends and a <= out._ends[-1]):
                raise ValueError(f"ranges must be ascending, disjoint and non-empty: {a}, {b}")
            out._starts.append(a)
            out._ends.append(b)
            out.count += b - a
        return out

    def add(self, seq: int) -> bool:
        """Add seq; False when it was there already."""
        starts, ends = self._starts, self._ends
        if ends and seq == ends[-1]:  # the next one of the last run
            ends[-1] = seq + 1
            self._merge(len(ends) - 1)
            self.count += 1
            return True
        i = bisect.bisect_right(starts, seq) - 1
        if i >= 0 and seq < ends[i]:
            return False
        if i >= 0 and seq == ends[i]:
            ends[i] = seq + 1
            self._merge(i)
        elif i + 1 < len(starts) and seq + 1 == starts[i + 1]:
            starts[i + 1] = seq
        else:
            starts.insert(i + 1, seq)
            ends.insert(i + 1, seq + 1)
        self.count += 1
        return True

    def _merge(self, i: int) -> None:
        starts, ends = self._starts, self._ends
        if i + 1 < len(starts) and ends[i] == starts[i + 1]:
            ends[i] = ends[i + 1]
            del starts[i + 1], ends[i + 1]

    def __contains__(self, seq: object) -> bool:
        if not isinstance(seq, int):
            return False
        i = bisect.bisect_right(self._starts, seq) - 1
        return i >= 0 and seq < self._ends[i]

    def covers(self, a: int, b: int) -> bool:
        """Every number of [a, b) is in the set (True for an empty interval)."""
        if b <= a:
            return True
        i = bisect.bisect_right(self._starts, a) - 1
        return i >= 0 and self._ends[i] >= b

    def ranges(self) -> list[list[int]]:
        """The ranges as ``[[a, b), ...]`` (ascending, disjoint, not adjacent)."""
        return [[a, b] for a, b in zip(self._starts, self._ends, strict=True)]

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[int]:
        for a, b in zip(self._starts, self._ends, strict=True):
            yield from range(a, b)


class DeliveryLedger:
    """The chunks one car has put and the recorder has not confirmed yet (module docstring).

    Parameters
    ----------
    mono_fn : the monotonic clock, s.
    max_bytes : payload bytes held at most; past it the oldest chunks are given up (counted).
    """

    def __init__(self, mono_fn: Callable[[], float] = time.monotonic,
                 max_bytes: int = LEDGER_MAX_BYTES) -> None:
        self._mono = mono_fn
        self._max_bytes = int(max_bytes)
        # (table, seq) -> (payload, time of its latest put, s); insertion = first-put order
        self._held: collections.OrderedDict[tuple[str, int], tuple[bytes, float]] = (
            collections.OrderedDict())
        self._bytes = 0
        self._lock = threading.Lock()  # put() runs on the sender thread
        self._confirmed: dict[str, SeqRanges] = {}
        self.final_confirmed = False
        self.receipts = 0
        self._receipt_at = -float("inf")  # when the newest receipt arrived, s
        self.resent = 0
        self.unconfirmed_dropped = 0

    def put(self, item: tuple[str, int, bytes]) -> None:
        """A chunk has just been put (`formation.process.telemetry_sender.TelemetrySender` on_sent,
        called on the sender thread)."""
        table, seq, payload = item
        key = (table, int(seq))
        now = self._mono()
        with self._lock:
            if self._is_confirmed(key):
                return
            old = self._held.get(key)
            self._held[key] = (payload, now)
            if old is None:
                self._bytes += len(payload)
            while self._bytes > self._max_bytes and len(self._held) > 1:
                _, (p, _) = self._held.popitem(last=False)
                self._bytes -= len(p)
                self.unconfirmed_dropped += 1

    def receive(self, tables: Mapping[TableName, Sequence[tuple[int, int]]], final: bool
                ) -> None:
        """Apply a receipt: per table the received ranges ``[[a, b), ...]``; `final`: the
        recorder has this car's final report."""
        confirmed = {str(table): SeqRanges.from_ranges(r) for table, r in tables.items()}
        with self._lock:
            self.receipts += 1
            self._receipt_at = self._mono()
            self._confirmed.update(confirmed)
            self.final_confirmed = self.final_confirmed or bool(final)
            for key in [k for k in self._held if self._is_confirmed(k)]:
                payload, _ = self._held.pop(key)
                self._bytes -= len(payload)

    def _is_confirmed(self, key: tuple[str, int]) -> bool:
        conf = self._confirmed.get(key[0])
        return conf is not None and key[1] in conf

    def due(self) -> list[tuple[str, int, bytes]]:
        """The chunks to put again now: put ``RESEND_AFTER_S`` or more before the newest
        receipt, which still lacks them (each at most once per ``RESEND_AFTER_S``)."""
        now = self._mono()
        with self._lock:
            cutoff = self._receipt_at - RESEND_AFTER_S
            out = [(t, s, p) for (t, s), (p, t_put) in self._held.items() if t_put <= cutoff]
            for t, s, p in out:  # not again before a later receipt shows it still missing
                self._held[(t, s)] = (p, now)
            self.resent += len(out)
        return out

    def confirmed(self, next_seq: Mapping[str, int], base: int = 0) -> bool:
        """A receipt confirmed every chunk ``base .. next_seq[table] - 1`` of every table and
        the final report."""
        with self._lock:
            if not self.final_confirmed:
                return False
            return all(n <= base or (table in self._confirmed
                                     and self._confirmed[table].covers(base, n))
                       for table, n in next_seq.items())

    @property
    def held(self) -> int:
        """Chunks not confirmed yet."""
        return len(self._held)

    def counters(self) -> dict[str, float]:
        """For the car's final report (``runtime.delivery_*``, counts when it was sent)."""
        return {"delivery_resent": self.resent,
                "delivery_unconfirmed_dropped": self.unconfirmed_dropped}
