"""The virtual clock: the same car processes on the same bus, run-clock time advanced by simulation.

``formation run SCENARIO --clock virtual`` (or ``[scenario] clock = "virtual"``) starts the same
processes as a real-time run (recorder, one ``formation car`` per car, the embedded router) and
writes the same run directory, but no car reads a clock: a car advances its own simulated time as
far as its inputs allow. The result is deterministic and equal to the one-process harness
(``agents/harness.py``, ``formation run --inprocess``) for the same file: every car executes the
harness's schedule and sees exactly the samples the harness delivers at each tick.

Conservative synchronisation (parallel discrete-event simulation, null messages)
-------------------------------------------------------------------------------
The harness delivers to a follower at event time t (a pre-roll publish instant, or a control
tick t_k = k / f) every copy whose due time t_source + d satisfies ``due <= t + 1e-12``, in
(due, push order) order, where d >= D_min = the link's fixed ``delay_s`` (jitter >= 0). So before
its event at t a follower needs every sample its predecessor will ever publish with
t_source + D_min <= t + 1e-12, and nothing else. Each car publishes, after every pose sample, a
*horizon* on ``RunKeys.horizon(car)``: ``(n, h)`` = "n samples (seq 0..n-1) have been sent and the
next one has t_source >= h" (h = next publish instant - 2 ns, a lower bound of the tick time that
serves it; +inf at the end). A follower may run its event at t once it holds seq 0..n-1 and
``fl(h + D_min) > fl(t + 1e-12)`` (float addition is monotonic, so no later copy can be due).

The lookahead this gives is exact: a follower runs up to one publish period plus D_min ahead of
its predecessor's last sample, and never needs to roll back. A larger lookahead based on the
reconstruction window (a follower evaluates its history at t - T, using samples up to about
t - T + half window) would *not* keep results identical: the window widens to a minimum count of
samples on each side (``agents.delayed_reference``: ``mid + m``), so after losses it uses samples
far beyond t - T + h, and staleness and the insert counters depend on the newest sample held.

Impairment in simulated time: the follower applies its link's ``LinkImpairment`` (same config and
seed as the harness, ``Scenario.link_seeds()``) once per sample in sequence order, at
t_arrival = t_source (the harness's ``decide(t_source)``), so delays, losses and outages come from
the same random streams and are applied in simulated time. The link table has the harness's rows
in the harness's order (one per copy at decide time; ``t_receive_s`` = the due time).

Transport: a horizon message carries the sample it follows (one key, one message per publish),
reliable with congestion control BLOCK; the processes are Zenoh clients of the launcher's router
in this mode (a star: no peer mesh forming while the run goes, which lost messages in a 21-car
test). A gap in the sequence numbers cannot be replayed and is an error (`VirtualClockError`),
never a silent difference. The usual `PoseSample` still goes on the pose key for observers.

Bad stops: a follower that gets no progress from its predecessor for ``FORMATION_VIRTUAL_WAIT_S``
(default ``HORIZON_WAIT_S``) of wall time raises `VirtualClockError` naming both cars and its
simulated time (a hung or dead predecessor; a dead one is also seen by the launcher at once), so a
run never deadlocks.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Literal, Protocol

import numpy as np
import zenoh
from pydantic import ValidationError

from agents.car import Car
from agents.schedule import DUE_TOL_S, LinkQueue, Schedule
from bus.encodings import HORIZON, POSE, encoding
from bus.impairment import LinkImpairment
from bus.messages import PoseSample, encode
from bus.session import undeclare_quietly
from formation.process.rt_loop import CarLoopHost
from formation.settings import DEFAULT_VIRTUAL_WAIT_S

ClockMode = Literal["real", "virtual"]
CLOCK_MODES: tuple[str, ...] = ("real", "virtual")
HORIZON_MARGIN_S = 2e-9  # h = next publish instant - this: a lower bound of its tick time, s
HORIZON_WAIT_S = DEFAULT_VIRTUAL_WAIT_S  # wall time without progress before failing, s
_ALIVE_S = 0.2  # a waiting car reports and checks for stop messages this often, s
log = logging.getLogger("formation.process.virtual_clock")
_HORIZON = struct.Struct("<4sqdqddd")
_HORIZON_TAG = b"HZN2"


class VirtualClockError(RuntimeError):
    """The virtual clock cannot go on deterministically (a gap, a hung or dead predecessor)."""


def encode_horizon(
    n_sent: int, t_next_s: float, seq: int = -1, t_source_s: float = math.nan,
    x_m: float = math.nan, y_m: float = math.nan,
) -> bytes:
    """A horizon message: n samples sent, the next one has t_source >= t_next_s (s).

    It carries the last sample itself (seq = n_sent - 1, its source time and measured
    position), so a follower needs one key; ``seq = -1``: a horizon alone (the end of a run).
    """
    return _HORIZON.pack(_HORIZON_TAG, int(n_sent), float(t_next_s), int(seq),
                         float(t_source_s), float(x_m), float(y_m))


def decode_horizon(payload: bytes) -> tuple[int, float, int, float, float, float] | str:
    """``(n_sent, t_next_s, seq, t_source_s, x_m, y_m)`` or why it is rejected; never raises."""
    if len(payload) != _HORIZON.size:
        return f"horizon payload of {len(payload)} bytes, expected {_HORIZON.size}"
    tag, n, t_next, seq, t_src, x, y = _HORIZON.unpack(payload)
    if tag != _HORIZON_TAG:
        return "not a horizon message"
    if n < 0 or t_next != t_next or t_next == -math.inf:
        return f"invalid horizon ({n}, {t_next})"
    if seq != -1 and (seq != n - 1 or not all(map(math.isfinite, (t_src, x, y)))
                      or not t_next >= t_src):
        return f"invalid sample in a horizon (seq {seq}, n {n}, t {t_src}, next {t_next})"
    return n, t_next, seq, t_src, x, y


def next_publish_lower_bound(next_pub: int, f_pub: float) -> float:
    """A lower bound (s) of the t_source of the publication with index ``next_pub``."""
    return next_pub / f_pub - HORIZON_MARGIN_S


class VirtualPublisher:
    """One car's samples with horizons, reliable with back-pressure (virtual clock only).

    The pose key gets the usual `PoseSample` too (for observers such as ``formation echo``).
    """

    def __init__(self, session: zenoh.Session, pose_key: str, horizon_key: str) -> None:
        self._pose = session.declare_publisher(
            pose_key, congestion_control=zenoh.CongestionControl.DROP, encoding=encoding(POSE)
        )
        self._horizon = session.declare_publisher(
            horizon_key, congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE, encoding=encoding(HORIZON),
        )
        self.sent = 0
        self.skipped = 0  # observer copies not sent (position outside the pose schema)

    def publish(self, car_id: str, t_s: float, y: np.ndarray, t_next_s: float) -> None:
        """Publish the sample (t_s, y) with the horizon (sent, t_next_s)."""
        x_m, y_m = float(y[0]), float(y[1])
        self._horizon.put(encode_horizon(self.sent + 1, t_next_s, self.sent, t_s, x_m, y_m))
        try:  # the observers' copy only: a diverged car (|x| > 1e6 m) must not end the run
            pose = PoseSample(car_id=car_id, seq=self.sent, t_source_s=t_s, x_m=x_m, y_m=y_m)
        except ValidationError:
            self.skipped += 1
            if self.skipped == 1:
                log.warning("virtual clock: %s at (%g, %g) m is outside the pose schema; its "
                            "observer copies are skipped (the run goes on, as --inprocess)",
                            car_id, x_m, y_m)
        else:
            self._pose.put(encode(pose))
        self.sent += 1

    def finish(self) -> None:
        """The last horizon: nothing more will come."""
        self._horizon.put(encode_horizon(self.sent, math.inf))

    def close(self) -> None:
        """Undeclare both publishers. Idempotent."""
        undeclare_quietly(self._pose, self._horizon)
        self._pose = self._horizon = None  # type: ignore[assignment]  # closed


class VirtualInbox:
    """A follower's input in simulated time: the harness's delivery rule over the real bus.

    Horizons arrive through a callback (Zenoh's thread appends the payload and sets an event);
    a waiting car blocks on the event, so waiting costs no CPU.

    Parameters
    ----------
    session : an open Zenoh session.
    horizon_key : the predecessor's horizon key.
    pred : the predecessor's id (for messages).
    impairment : the link's impairment (same config and seed as the harness's).
    min_delay_s : D_min, the link's fixed delay (the lookahead beyond the next publish), s.
    alive : called while waiting (every ``_ALIVE_S``); False stops the wait.
    wait_s : wall time without progress before `VirtualClockError`, s.
    """

    def __init__(
        self, session: zenoh.Session, horizon_key: str, pred: str,
        impairment: LinkImpairment, min_delay_s: float, alive: Callable[[], bool],
        wait_s: float = HORIZON_WAIT_S,
    ) -> None:
        self.pred = pred
        self.impairment = impairment
        self.min_delay_s = float(min_delay_s)
        self.alive = alive
        self.wait_s = float(wait_s)
        self._queue: deque[bytes] = deque()
        self._event = threading.Event()
        self.rejected: dict[str, int] = {}
        self.received = 0  # samples taken from the bus (seq 0..received-1)
        self.released = 0
        self.dropped = 0
        self.h_n = 0
        self.h_t = -math.inf
        self.link = LinkQueue(keep_latencies=True)  # the harness's link, rows in its order
        self._sub = session.declare_subscriber(horizon_key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh's thread
        self._queue.append(sample.payload.to_bytes())
        self._event.set()

    # ----------------------------------------------------------------- bus
    def _pump(self) -> bool:
        """Admit everything that has come; True if anything did."""
        q = self._queue
        if not q:
            return False
        while q:
            h = decode_horizon(q.popleft())
            if isinstance(h, str):
                self.rejected["horizon"] = self.rejected.get("horizon", 0) + 1
                log.warning("virtual clock: rejected a horizon of %s: %s", self.pred, h)
                continue
            n, t_next, seq, t_src, x, y = h
            if seq >= 0:
                self._admit(seq, t_src, x, y)
            if n >= self.h_n and t_next >= self.h_t:
                self.h_n, self.h_t = n, t_next
        return True

    def _admit(self, seq: int, t_src: float, x: float, y: float) -> None:
        if seq != self.received:
            raise VirtualClockError(
                f"virtual clock: sample {seq} of {self.pred} arrived when {self.received} was "
                "expected (a lost or repeated sample cannot be replayed deterministically)"
            )
        self.received += 1
        if not self.link.send(seq, t_src, x, y, self.impairment.decide(t_src, seq)):
            self.dropped += 1

    def _ready(self, t: float) -> bool:
        if self.received < self.h_n:
            return False
        return self.h_t + self.min_delay_s > t + DUE_TOL_S

    def wait_for(self, t: float) -> None:
        """Block until every copy due by event time t is held."""
        self._pump()
        if self._ready(t):
            return
        last = time.monotonic()
        while True:
            self._event.wait(_ALIVE_S)
            self._event.clear()
            if self._pump():
                last = time.monotonic()
                if self._ready(t):
                    return
            if not self.alive():
                raise VirtualClockError("virtual clock: stopped while waiting")
            if time.monotonic() - last > self.wait_s:
                raise VirtualClockError(
                    f"virtual clock: no progress from {self.pred} for {self.wait_s:g} s of wall "
                    f"time (it has published up to t = {self.h_t:.4f} s, {self.h_n} samples; "
                    f"this car needs more at its t = {t:.4f} s): the predecessor hung or died"
                )

    def deliver(self, t: float, car: Car) -> int:
        """The harness's ``deliver(car, t)``: insert every copy due by t; the number inserted."""
        self.wait_for(t)
        n = self.link.deliver(t, car)
        self.released += n
        return n

    # ----------------------------------------------------------------- bookkeeping
    def take_latencies(self) -> list[float]:
        """Latencies (s) of the copies delivered since the last call."""
        return self.link.take_latencies()

    def take_log(self, final: bool = False) -> dict[str, np.ndarray]:
        """Link rows (``LINK_COLUMNS``) settled so far, in the harness's order; all when final."""
        return self.link.take_settled(final)

    def close(self) -> None:
        """Undeclare the subscriber. Idempotent."""
        sub, self._sub = self._sub, None  # type: ignore[assignment]  # closed
        undeclare_quietly(sub)


def run_virtual(proc: VirtualCarProcess) -> None:
    """The harness's schedule for one car, paced by its inputs instead of the wall.

    Pre-roll publish instants t_j = j / f_pub (j from ceil(-preroll f_pub) to -1): deliver, then
    publish the pre-roll measurement; then ``Car.start(0)`` and ticks t_k = k dt: deliver, tick,
    publish when a publish instant is due (``agents.harness.simulate``, line for line).
    """
    tm = proc.sim.timing
    sched = Schedule.of(tm, proc.preroll_s)
    f_pub, dt, substeps = sched.f_pub, sched.dt, int(tm.rk4_substeps)
    car, inbox, pub, cid = proc.car, proc.inbox, proc.vpub, proc.car_id
    ticks_per_chunk = max(1, int(round(proc.chunk_s * tm.control_rate_hz)))
    ticks_per_report = max(1, int(round(proc.report_s * tm.control_rate_hz)))
    pubs_per_report = max(1, int(round(proc.report_s * f_pub)))
    for j, t in sched.preroll():
        if inbox is not None:
            inbox.deliver(t, car)
        pub.publish(cid, t, car.measured_position(t), next_publish_lower_bound(j + 1, f_pub))
        proc.t_last = t
        if (j - sched.j0) % pubs_per_report == 0:
            proc.periodic("preroll", None)
            if proc.stop.is_set():
                return
    car.start(0.0)
    proc.state = "running"
    rows = proc.tables.cars
    for k, t, next_pub in sched.ticks():
        if inbox is not None:
            inbox.deliver(t, car)
        rec = car.tick(t, dt, substeps)
        rows.append(rec.row())
        proc.stale_ticks += rec.stale
        if next_pub is not None:
            pub.publish(cid, t, rec.y_meas, next_publish_lower_bound(next_pub, f_pub))
        proc.t_last = t
        if (k + 1) % ticks_per_chunk == 0:
            proc.flush_tables()
            rows = proc.tables.cars
        if (k + 1) % ticks_per_report == 0:
            proc.periodic("running", rec)
            if proc.stop.is_set():
                break
    pub.finish()


class VirtualCarProcess(CarLoopHost, Protocol):
    """What `run_virtual` needs besides `CarLoopHost`: the virtual inbox and publisher."""

    inbox: VirtualInbox | None
    vpub: VirtualPublisher


VIRTUAL_SLOWDOWN_ALLOWANCE = 2.0  # launcher's overall deadline: this x cars x duration, wall s


def virtual_progress(t_sim_s: float, advanced_s: float, wall_s: float) -> str:
    """Progress of a virtual-clock run: simulated time (s) and the speed factor.

    ``advanced_s`` simulated seconds took ``wall_s`` wall seconds (speed = their ratio).
    """
    if not (math.isfinite(advanced_s) and math.isfinite(wall_s) and wall_s > 0):
        return f"sim t = {t_sim_s:7.2f} s"
    return f"sim t = {t_sim_s:7.2f} s, {advanced_s / wall_s:5.2f} x real time"


__all__ = [
    "CLOCK_MODES", "ClockMode", "HORIZON_WAIT_S", "VIRTUAL_SLOWDOWN_ALLOWANCE",
    "VirtualClockError", "VirtualInbox", "VirtualPublisher", "decode_horizon", "encode_horizon",
    "next_publish_lower_bound", "run_virtual", "virtual_progress",
]
