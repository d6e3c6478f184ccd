"""Telemetry puts off the control thread: one sender thread behind a bounded queue.

A car's telemetry chunks go out reliably with blocking congestion control (losing recorded data
is worse than slowing a publisher), and such a put waits whenever the router or the recorder is
slow: 6-30 ms were measured inside the real-time loop, i.e. 6-30 late ticks each time.
So the loop only encodes a chunk and hands it to `TelemetrySender.submit`; this module's thread
does the puts. Zenoh's ``put`` releases the GIL while it waits, so a blocked put does not stall
the control thread.

Nothing is dropped silently:

- a full queue makes ``submit`` wait for room (the car slows down, its late ticks show it, and
  the waits are counted: ``queue_waits``, ``queue_wait_max_s``), it never discards a chunk;
- a put that raises is retried ``PUT_ATTEMPTS`` times (``PUT_RETRY_S`` apart), then the chunk
  is counted as lost per table (``lost``) and logged with its table and sequence number; the
  recorder independently reports every chunk it did not receive (``missing_chunks``);
- ``close`` waits (bounded) for the queue to drain and counts what it could not send; a put
  still blocked after that is abandoned: its chunk counts as lost and its late outcome is
  ignored, so the counters are final once ``close`` returns (the caller then closes the session).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

from bus.session import wait_until

log = logging.getLogger("formation.car")

QUEUE_CHUNKS = 256  # chunks waiting at most (0.1 s chunks, 3 tables: ~8 s of a car's data)
PUT_ATTEMPTS = 3
PUT_RETRY_S = 0.05
CLOSE_WAIT_S = 10.0  # close(): how long to wait for the queue to drain, s
JOIN_WAIT_S = 1.0  # close(): how long the thread may take to end after the queue drained, s

_STOP = object()


@dataclass
class SenderCounters:
    """What the sender did (all counts since start)."""

    sent: int = 0
    queue_waits: int = 0  # submits that found the queue full and waited for room
    queue_wait_max_s: float = 0.0
    retries: int = 0
    lost: dict[str, int] = field(default_factory=dict)  # chunks given up, per table

    def as_dict(self) -> dict[str, float]:
        """Flat counters for the car's final report (``lost_<table>`` per table)."""
        d: dict[str, float] = {"sent": self.sent, "queue_waits": self.queue_waits,
                               "queue_wait_max_s": self.queue_wait_max_s,
                               "retries": self.retries}
        d.update({f"lost_{t}": n for t, n in self.lost.items()})
        return d


class TelemetrySender:
    """Puts payloads with ``put`` on a thread of its own, in submission order.

    Parameters
    ----------
    put : the publisher's put (may block; may raise).
    name : thread name (diagnostics).
    capacity : chunks the queue holds before ``submit`` waits.
    on_sent : called on the sender thread with ``(table, seq, payload)`` after each successful
        put (``bus.liveliness.BusLink.keep``: the chunks to resend after a router loss).
    """

    def __init__(self, put: Callable[[bytes], object], name: str = "telemetry",
                 capacity: int = QUEUE_CHUNKS,
                 on_sent: Callable[[tuple[str, int, bytes]], object] | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"TelemetrySender: capacity must be >= 1, got {capacity}")
        self._put = put
        self._on_sent = on_sent
        self._q: queue.Queue[object] = queue.Queue(maxsize=capacity)
        self.counters = SenderCounters()
        self._closed = False
        self._lock = threading.Lock()  # the thread's counting against close's abandoning
        self._in_flight: str | None = None  # table of the chunk being put
        self._abandoned = False  # close gave up on the thread: its outcomes are not counted
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, table: str, seq: int, payload: bytes) -> None:
        """Queue one chunk; waits for room when the queue is full (counted), never drops."""
        if self._closed:
            raise RuntimeError("TelemetrySender.submit after close")
        item = (table, seq, payload)
        try:
            self._q.put_nowait(item)
            return
        except queue.Full:
            pass
        t0 = time.monotonic()
        self._q.put(item)
        c = self.counters
        c.queue_waits += 1
        c.queue_wait_max_s = max(c.queue_wait_max_s, time.monotonic() - t0)

    @property
    def native_id(self) -> int:
        """The sender thread's kernel id (rt_loop runs it one FIFO priority below the loop)."""
        return int(self._thread.native_id or 0)

    def pending(self) -> int:
        """Chunks queued or being put."""
        return self._q.unfinished_tasks

    def drain(self, timeout_s: float) -> bool:
        """Wait until every submitted chunk was put (or given up); False on timeout."""
        return wait_until(lambda: self._q.unfinished_tasks == 0, timeout_s)

    def close(self, timeout_s: float = CLOSE_WAIT_S) -> int:
        """Send what is queued (waiting at most timeout_s), stop the thread; chunks not sent.

        Chunks still queued at the timeout are counted as lost (per table) and logged, and so is
        a put that has not returned ``JOIN_WAIT_S`` later (the thread is abandoned: whatever that
        put does afterwards is not counted). The counters are final when this returns.
        """
        if self._closed:
            return 0
        self._closed = True
        drained = self.drain(timeout_s)
        unsent = 0
        if not drained:
            while True:
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    break
                if item is not _STOP:
                    with self._lock:
                        # a queued item is (table, seq, payload):
                        self._count_lost(item[0])  # type: ignore[index]
                    unsent += 1
                self._q.task_done()
        self._q.put(_STOP)  # the queue is empty now: never blocks
        self._thread.join(timeout=JOIN_WAIT_S)
        if self._thread.is_alive():
            with self._lock:
                self._abandoned = True
                if self._in_flight is not None:
                    self._count_lost(self._in_flight)
                    unsent += 1
        if unsent:
            log.error("telemetry: %d chunks not sent within %.1f s at close (lost: %s)",
                      unsent, timeout_s, self.counters.lost)
        return unsent

    def _count_lost(self, table: str) -> None:
        self.counters.lost[table] = self.counters.lost.get(table, 0) + 1

    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is _STOP:
                    return
                table, seq, payload = cast(tuple[str, int, bytes], item)
                self._send(table, seq, payload)
            finally:
                self._q.task_done()

    def _send(self, table: str, seq: int, payload: bytes) -> None:
        c = self.counters
        for attempt in range(1, PUT_ATTEMPTS + 1):
            with self._lock:
                if self._abandoned:
                    return
                self._in_flight = table
            try:
                self._put(payload)
                ok, exc = True, None
            except Exception as e:  # noqa: BLE001 - counted, logged, never kills the thread
                ok, exc = False, e
            with self._lock:
                self._in_flight = None
                if self._abandoned:  # close counted this chunk as lost already
                    return
                if ok:
                    c.sent += 1
            if ok:
                if self._on_sent is not None:  # outside the lock (BusLink.keep takes its own)
                    self._on_sent((table, seq, payload))
                return
            with self._lock:
                if attempt == PUT_ATTEMPTS:
                    self._count_lost(table)
                    log.error("telemetry: chunk %s #%d lost after %d attempts: %s", table, seq,
                              attempt, exc)
                    return
                c.retries += 1
            time.sleep(PUT_RETRY_S)
