"""The real-time loop of one car process (``--clock real``): the nominal grid, caught up when late.

A car in this tool emulates a car with its own computer; the shared machine's scheduling noise
belongs to the emulation, not to the system studied. So the loop runs the exact sampled-data
system whatever the wall clock does:

- ticks on the nominal grid t_k = k / f of the car's run clock: tick k samples, computes and
  applies its input *at t_k* and holds it for exactly dt = 1 / f (the plant advances once per
  tick, by dt; the observer's ZOH matrix Phi(dt) is constant, computed once);
- a tick that wakes late is not skipped: it runs at once with t_k, and the following ticks run back
  to back until the loop is on time again (catch-up). Except after a freeze: a tick more than
  ``FROZEN_S`` late (the process was stopped, e.g. a ``[[faults]]`` pause) jumps to the current
  tick; ``Car.tick`` first moves the plant over the frozen interval under the held input, as a real
  car's would while its computer is frozen (counted in the timing table's ``skipped``: the ticks
  jumped over just before this one). ``lateness_s`` in the
  timing table (the wall time the tick ran minus t_k) says how far behind the loop was;
- arrivals are stamped: a sample taken from the bus within ``ARRIVAL_TOL`` periods of a tick's
  time counts as arrived by that time (it came during the wake-up latency, or before); one taken
  later (a late, catching-up tick) is stamped with the actual time and waits for the first tick
  whose time has passed it (`bus.subscription.PoseSubscriber.drain(now_s, arrival_s)`). A
  follower therefore uses only the samples that had arrived by its tick's own time;
- the pre-roll runs on the control grid too (drained every period, published at the publish
  instants, source time the nominal instant);
- after start-up, before the start message: ``gc.collect(); gc.freeze()`` (`freeze_startup`:
  the start-up objects are never scanned again).

Whether the loop held real time is judged afterwards from the timing table
(``formation/analysis/realtime.py``: late ticks and the largest lag, with documented bounds).

Scheduling, from the car process's settings (`formation.settings.Settings`: the environment
``formation run`` starts it with; ``docs/settings.md``):

- ``FORMATION_RT_PRIORITY=auto`` (the default): SCHED_FIFO at ``AUTO_PRIORITY`` for every thread
  of the car process when the system permits it (root or CAP_SYS_NICE) *and* the run's cars fit
  the CPUs: n_cars * rate * ``AUTO_TICK_CPU_S`` <= ``AUTO_CPU_SHARE`` * CPUs and at most
  ``AUTO_CARS_PER_CPU`` cars per CPU (`auto_fifo`; on 2 CPUs the paper pair and chain5 at 1 kHz
  fit, chain20 does not). Otherwise time-shared: FIFO cars that overload the cores would starve
  the router and the recorder, which the kernel's RT throttling (``sched_rt_runtime_us``) leaves
  5 % of the time. A refusal falls back to time-sharing; what was applied is in the car's log and
  in ``metrics.json["realtime"]["cars"][car]["runtime"]["scheduling"]``.
- ``FORMATION_RT_PRIORITY=N`` (1..99): SCHED_FIFO at priority N whatever the load; ``off`` (or
  ``0``): time-shared.
- ``FORMATION_RT_CPUS=0,1``: CPU affinity of the car process.
- ``FORMATION_RT_WAKE_ROTATE`` (default on): the cars' wake order rotates from tick to tick
  (`wake_offsets`); off: every car wakes at t_k.
- ``FORMATION_RT_PIN`` (default off): the control thread of car i (scenario order) alone on CPU
  i mod n of the n CPUs the process may use; Zenoh's and the sender's threads on the other CPUs,
  one FIFO priority below the control threads. Meant for as many cars as CPUs (the paper pair on
  2 CPUs): with more cars it makes the loops later and drops pose samples, so it is not the
  default.
- ``FORMATION_RT_GC_FREEZE`` (default on): off: no ``gc.freeze()`` (diagnostics: shows the
  collector's pauses, logged per generation at the end of every run either way).
"""

from __future__ import annotations

import gc
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from agents.car import Car, TickRecord
from agents.config import CarConfig, SimConfig
from agents.delayed_reference import PositionSample
from agents.plant import preroll_state
from agents.references import make_reference
from agents.schedule import PUB_TOL_S, next_publish_index
from bus.clock import RunClock
from bus.session import StopFlag
from formation.process.host_steal import StealMeter
from formation.settings import Settings, env_name

log = logging.getLogger("formation.car")

ARRIVAL_TOL = 0.5  # of a control period: a sample taken this soon after t_k arrived by t_k
LONG_SLEEP_S = 0.05  # sleeps longer than this wait on the stop flag (interruptible), s
GC_PAUSE_WARN_S = 0.002  # a longer collector pause is logged as a warning, s
FROZEN_S = 0.5  # a tick later than this: the process was frozen; skip to the current tick, s
ENV_PRIORITY, ENV_CPUS, ENV_PIN = (env_name(f) for f in ("rt_priority", "rt_cpus", "rt_pin"))
WAKE_STEP_S = 20e-6  # wake_offsets: between two cars' wake-ups at one tick, s
WAKE_SPREAD_S = 100e-6  # wake_offsets: the latest car's offset at most, s
AUTO_PRIORITY = 10  # SCHED_FIFO priority of the default (auto) scheduling
AUTO_TICK_CPU_S = 200e-6  # CPU per tick of a car process, all threads (bench_runtime --only tick)
AUTO_CPU_SHARE = 0.75  # auto FIFO only while the cars need at most this share of the CPUs
AUTO_CARS_PER_CPU = 4  # ... and there are at most this many cars per CPU (see auto_fifo)


class CarLoopHost(Protocol):
    """What a car loop, real-time or virtual, needs from ``formation.process.car.CarProcess``."""

    sim: SimConfig
    settings: Settings  # the process's settings (scheduling, wake order, garbage collector)
    car: Car
    car_id: str
    preroll_s: float
    chunk_s: float
    report_s: float
    stop: StopFlag
    tables: Any
    state: str
    t_last: float
    stale_ticks: int

    def periodic(self, state: str, rec: TickRecord | None) -> None:
        """Report progress, check control messages and the supervisor."""

    def flush_tables(self) -> None:
        """Send the buffered rows as telemetry chunks."""


class RealtimeCarProcess(CarLoopHost, Protocol):
    """What the real-time loop needs besides `CarLoopHost`: the bus and the car's own clock."""

    clock_offset_s: float
    clock_drift_ppm: float
    car_index: int  # the car's place in the scenario's car list (wake order, pinning)
    flush_phase: float  # in [0, 1): where in the chunk period this car flushes (staggered)
    host_steal: dict[str, float]  # steal over the control loop (formation/process/host_steal.py)

    def receive(self, t_tick_s: float, t_arrival_s: float) -> None:
        """Take the bus's samples (stamped t_arrival_s) and insert those due at t_tick_s."""

    def publish_pose(self, t_s: float, y: np.ndarray) -> None:
        """Publish a measured position with source time t_s."""

    def preroll_position(self, t_s: float) -> np.ndarray | None:
        """The measured position to publish at pre-roll time t_s (None: nothing to publish)."""

    # Hooks of a car that speaks ROS 2 (formation/ros2/), None otherwise: ``actuate(t_k, rec)``
    # after every tick (a robot body's command), ``view(t_k, rec)`` at the publish instants.
    actuate: Callable[[float, TickRecord], None] | None
    view: Callable[[float, TickRecord], None] | None


def auto_fifo(n_cars: int, rate_hz: float, cpus: int | None = None) -> tuple[bool, str]:
    """Whether the default scheduling asks for SCHED_FIFO, and why (for the log).

    The car count is bounded as well as the CPU estimate: many FIFO cars, each cheap, still keep
    the router's threads from running often enough to renew the liveliness tokens, and the cars
    would take the launcher for gone and stop.
    """
    cpus = cpus or len(os.sched_getaffinity(0)) or 1  # the CPUs this process may use
    need = n_cars * rate_hz * AUTO_TICK_CPU_S
    few = n_cars <= AUTO_CARS_PER_CPU * cpus
    fits = need <= AUTO_CPU_SHARE * cpus and few
    return fits, (f"{n_cars} cars at {rate_hz:g} Hz need about {need:.2f} of {cpus} CPUs "
                  f"({'within' if need <= AUTO_CPU_SHARE * cpus else 'over'} "
                  f"{AUTO_CPU_SHARE:g} x; {'at most' if few else 'more than'} "
                  f"{AUTO_CARS_PER_CPU} cars per CPU)")


def apply_rt_options(rt: Settings, n_cars: int, rate_hz: float,
                     background: tuple[int, ...] = (), slot: int | None = None) -> list[str]:
    """Apply ``rt``'s CPU affinity, priority and pinning (module docstring); what was applied
    (for the log).

    ``n_cars``, ``rate_hz``: the run's, for the default (``auto``) priority. ``background``:
    native ids of threads that get SCHED_FIFO one below the others (the telemetry sender): FIFO
    threads of equal priority do not preempt each other, so a sender busy in a put would hold the
    core against the control thread, and a time-shared one would be preempted while holding the
    GIL, the control thread waiting for it. ``slot``: the car's place for pinning. A refusal by the
    system (permissions) falls back to time-sharing, logged (a warning when the priority was asked
    for explicitly).
    """
    done: list[str] = []
    if rt.rt_cpus is not None:
        try:
            os.sched_setaffinity(0, set(rt.rt_cpus))
            done.append(f"affinity {list(rt.rt_cpus)}")
        except OSError as exc:
            log.warning("%s=%s refused by the system: %s", ENV_CPUS,
                        ",".join(map(str, rt.rt_cpus)), exc)
    prio = rt.rt_priority
    auto = prio == "auto"
    if auto:
        fits, why = auto_fifo(n_cars, rate_hz)
        if not fits:
            return [*done, f"time-shared (auto: {why})"]
        p = AUTO_PRIORITY
    elif prio == "off":
        return [*done, f"time-shared ({ENV_PRIORITY}=off)"]
    else:
        p = int(prio)
    pin = rt.rt_pin and slot is not None
    if pin:  # every thread but this (the control) one one FIFO priority below it
        me = threading.get_native_id()
        background = tuple(t for t in _thread_ids() if t != me)
    try:
        n = _fifo_all_threads(p, background)
        done.append(f"SCHED_FIFO {p} ({n} threads{', auto' if auto else ''}"
                    f"{f', {len(background)} at {max(1, p - 1)}' if background else ''})")
    except OSError as exc:
        (log.info if auto else log.warning)(
            "%s=%s: SCHED_FIFO refused by the system: %s (running time-shared)",
            ENV_PRIORITY, prio, exc)
        done.append(f"time-shared (SCHED_FIFO refused: {exc.strerror or exc})")
    if pin:
        # slot is an int where pinning is on:
        done.append(_pin_control_thread(int(slot)))  # type: ignore[arg-type]
    return done


def apply_car_scheduling(proc: Any) -> None:
    """`apply_rt_options` for a car process (a first start and a restart alike): its run's car
    count and rate, its telemetry sender one FIFO priority below, its own slot for pinning;
    what was applied goes to ``proc.scheduling`` (final report) and the log."""
    applied = apply_rt_options(proc.settings, len(proc.sim.cars),
                               proc.sim.timing.control_rate_hz,
                               background=(proc.sender.native_id,), slot=proc.car_index)
    proc.scheduling = ", ".join(applied)
    log.info("car %s: %s", proc.car_id, proc.scheduling)


def _thread_ids() -> list[int]:
    return [int(t) for t in os.listdir("/proc/self/task")] if os.path.isdir("/proc/self/task") \
        else []


def _pin_control_thread(slot: int) -> str:
    """The calling (control) thread on CPU ``slot % n`` of the n CPUs this process may use, every
    other thread of the process on the other CPUs; what was done (for the log)."""
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) < 2:
        return f"{ENV_PIN}=1 ignored (one CPU)"
    own = allowed[slot % len(allowed)]
    me = threading.get_native_id()
    for tid in _thread_ids():
        try:
            os.sched_setaffinity(tid, {own} if tid == me else set(allowed) - {own})
        except ProcessLookupError:  # a thread that has just ended
            continue
        except OSError as exc:
            log.warning("%s=1: affinity refused by the system: %s", ENV_PIN, exc)
            return f"{ENV_PIN}=1 refused ({exc.strerror or exc})"
    return f"control thread on CPU {own}, the other threads off it"


def _fifo_all_threads(priority: int, background: tuple[int, ...] = ()) -> int:
    """SCHED_FIFO for every thread of this process (Zenoh's I/O threads too), the
    ``background`` ones at ``priority - 1`` (>= 1); how many threads.

    ``sched_setscheduler(0, ...)`` would change the calling thread only (Linux): a FIFO control
    loop whose session threads stay time-shared gets its samples late and loses some under load.
    """
    tids = _thread_ids() or [0]
    param = os.sched_param(priority)
    lower = os.sched_param(max(1, priority - 1))
    n = 0
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, lower if tid in background else param)
            n += 1
        except ProcessLookupError:  # a thread that has just ended
            continue
    return n


class GcPauses:
    """Garbage-collector pauses of this process, per generation (``gc.callbacks``; cheap).

    A full (generation 2) collection of a car process's start-up objects takes tens of
    milliseconds; without ``gc.freeze()`` one comes every few seconds and stalls the loop. The
    loop logs ``summary()`` at its end.
    """

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.max_s = [0.0, 0.0, 0.0]
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        g = min(int(info.get("generation", 2)), 2)
        d = time.perf_counter() - self._t0
        self.count[g] += 1
        if d > self.max_s[g]:
            self.max_s[g] = d

    def __enter__(self) -> GcPauses:
        gc.callbacks.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)

    def summary(self) -> str:
        """``gen0 n (max x ms), gen1 ..., gen2 ...``."""
        return ", ".join(f"gen{g} {self.count[g]} (max {1e3 * self.max_s[g]:.2f} ms)"
                         for g in range(3))


def warm_up(cfg: CarConfig, sim: SimConfig, ticks: int = 20) -> None:
    """Run a throw-away copy of the car for a few ticks during start-up (before the start).

    First calls are slow (numpy/LAPACK paths, the observer's matrix exponential, lazily built
    caches): done by every car at t = 0 together, they would make all of them late at once. The
    copy
    (a follower fed its own pre-roll line as the predecessor's samples) shares nothing with the
    real car: its own plant, sensor (noise from a separate generator) and controller.
    """
    dt = 1.0 / sim.timing.control_rate_hz
    reference = make_reference(sim.reference) if cfg.role == "leader" else None
    car = Car(cfg, reference, np.random.default_rng(0))
    if car.history is not None:
        f_pub = sim.timing.publish_rate_hz
        for j in range(-int(f_pub), 1):
            t = j / f_pub
            # initial is resolved before a car runs:
            x, y = preroll_state(cfg.initial, t - cfg.delay_s)[:2]  # type: ignore[arg-type]
            car.receive(PositionSample(j + int(f_pub), t - cfg.delay_s, t, float(x), float(y)))
    car.start(0.0)
    for k in range(ticks):
        car.tick(k * dt, dt, int(sim.timing.rk4_substeps)).row()


def freeze_startup(enabled: bool) -> bool:
    """``gc.collect(); gc.freeze()`` once start-up is done, before the start message, when
    `enabled` (``FORMATION_RT_GC_FREEZE``); True if done.

    Not at t = 0: a full collection costs tens of milliseconds per process, and every car
    collecting at the same instant would make all of them late together.
    """
    if not enabled:
        return False
    gc.collect()
    gc.freeze()  # start-up objects: never scanned again (no full collections of them)
    return True


def sleep_until(clock: RunClock, stop: StopFlag, t_run_s: float) -> None:
    """Sleep until the run clock reads ``t_run_s`` (absolute deadline, no drift).

    Short sleeps (a control period) use time.sleep, the more precise here; long ones wait on
    the stop flag, so SIGINT/SIGTERM end them at once.
    """
    delay = clock.seconds_until(t_run_s)
    if delay > LONG_SLEEP_S:
        stop.wait(delay)
    elif delay > 0:
        time.sleep(delay)


def tick_offset(phase: float, period_ticks: int, pub_ticks: int = 0) -> int:
    """The offset (ticks) of a car's periodic work (flush, report) within its period.

    The work runs at the ticks k with (k + 1 + offset) % period_ticks == 0. Every car on the
    same grid flushing at the same tick would make all of them late together, so the cars'
    phases in [0, 1) spread it. With ``pub_ticks`` (control ticks per publish period, >= 2,
    dividing the period) the work also falls mid-way between two publish instants, away from
    every car's publish and the followers' receive, which a flush's put would otherwise meet.
    """
    if pub_ticks < 2 or period_ticks % pub_ticks:
        return int(phase * period_ticks) % period_ticks
    slots = period_ticks // pub_ticks
    pos = (phase % 1.0) * slots
    j = int(pos) % slots
    within = int(pub_ticks * (0.4 + 0.2 * (pos - int(pos))))  # 4..5 of 10: between publishes
    return (-1 - (j * pub_ticks + within)) % period_ticks


def wake_offsets(rotate: bool, n_cars: int, index: int) -> tuple[float, ...]:
    """Per tick k, ``offsets[k % len(offsets)]`` (s) is added to this car's wake-up time.

    With `rotate` (``FORMATION_RT_WAKE_ROTATE``, the default) car i (``index``, scenario order)
    of n wakes ((i + k) mod n) x step after t_k (step ``WAKE_STEP_S``, the whole spread at most
    ``WAKE_SPREAD_S``), so the car that a CPU runs last at a tick's shared instant changes every
    tick: equal-priority FIFO threads woken at the same instant run one after the other, in an
    order that can stay the same tick after tick, and one car would always be the latest. The
    tick's time stays t_k (physics untouched); its lateness includes the offset. Without
    `rotate`: every car at t_k.
    """
    if not rotate or n_cars < 2:
        return (0.0,)
    i = index % n_cars
    step = min(WAKE_STEP_S, WAKE_SPREAD_S / (n_cars - 1))
    return tuple(((i + j) % n_cars) * step for j in range(n_cars))


def arrival_stamp(t_now_s: float, t_tick_s: float, tol_s: float) -> float:
    """The arrival stamp of samples taken at t_now_s by the tick of time t_tick_s (s)."""
    return t_tick_s if t_now_s - t_tick_s <= tol_s else t_now_s


def preroll_realtime(proc: RealtimeCarProcess, clock: RunClock) -> bool:
    """Drive the straight pre-roll until t = 0 on the control grid; False when stopped early.

    The bus is drained every control period (polling only at the publish instants would
    quantise every pre-roll sample's arrival to the publish period); the measured pre-roll
    position
    is published at the publish instants j / f_pub (served by the first control instant at or
    after each, source time that instant, as in the run).
    """
    tm = proc.sim.timing
    f_pub, f_ctrl = tm.publish_rate_hz, tm.control_rate_hz
    dt = 1.0 / f_ctrl
    tol = ARRIVAL_TOL * dt
    k = math.ceil(max(-proc.preroll_s, clock.now()) * f_ctrl - 1e-9)
    next_pub = math.ceil(k * dt * f_pub - PUB_TOL_S)  # index of the next publish instant
    next_report = -math.inf
    while k < 0:
        t_k = k * dt
        sleep_until(clock, proc.stop, t_k)
        if proc.stop.is_set():
            return False
        t_now = clock.now()
        if t_now >= 0.0:
            break
        proc.receive(t_k, arrival_stamp(t_now, t_k, tol))
        if next_pub / f_pub <= t_k + PUB_TOL_S:
            y = proc.preroll_position(t_k)
            if y is not None:
                proc.publish_pose(t_k, y)
            next_pub = next_publish_index(t_k, f_pub)
        proc.t_last = t_k
        if t_k >= next_report:
            proc.periodic("preroll", None)
            next_report = t_k + proc.report_s
        k += 1
    return True


def run_realtime(proc: RealtimeCarProcess, clock: RunClock, first_tick: int = 0) -> None:
    """The control loop on the nominal grid (module docstring); rows into ``proc.tables``.

    ``first_tick``: k of the first tick (a restarted car starts at its t0,
    formation/process/restart.py).
    """
    tm = proc.sim.timing
    f_ctrl = tm.control_rate_hz
    dt = 1.0 / f_ctrl
    tol = ARRIVAL_TOL * dt
    n_ticks = int(round(tm.duration_s * f_ctrl))
    substeps = int(tm.rk4_substeps)
    ticks_per_chunk = max(1, int(round(proc.chunk_s * f_ctrl)))
    ticks_per_report = max(1, int(round(proc.report_s * f_ctrl)))
    if not proc.car.started:  # a restarted car is already started (formation/process/restart.py)
        proc.car.start(0.0)
    proc.state = "running"
    # StealMeter: the host's share (formation/process/host_steal.py)
    with GcPauses() as pauses, StealMeter() as steal:
        _ticks(proc, clock, n_ticks, dt, tol, substeps, ticks_per_chunk, ticks_per_report,
               first_tick)
    proc.host_steal = steal.as_dict()
    (log.warning if max(pauses.max_s) > GC_PAUSE_WARN_S else log.info)(
        "car %s: garbage collector pauses during the run (%d objects frozen): %s", proc.car_id,
        gc.get_freeze_count(), pauses.summary())


def _ticks(
    proc: RealtimeCarProcess, clock: RunClock, n_ticks: int, dt: float, tol: float,
    substeps: int, ticks_per_chunk: int, ticks_per_report: int, first_tick: int = 0,
) -> None:
    """The tick loop proper (see `run_realtime`), from tick ``first_tick``."""
    tm = proc.sim.timing
    f_pub = tm.publish_rate_hz
    car = proc.car
    skewed = proc.clock_offset_s != 0.0 or proc.clock_drift_ppm != 0.0
    rate = 1.0 + proc.clock_drift_ppm * 1e-6  # car clock seconds per run-clock second
    offset = proc.clock_offset_s
    pub_tol = PUB_TOL_S  # a local: no module-global lookup per tick
    next_pub = math.ceil(first_tick * dt * f_pub - pub_tol)  # the first publish instant due
    cars_rows, timing_rows = proc.tables.cars, proc.tables.timing
    # staggered: k + 1 + off is a multiple of the period at this car's flush / report ticks
    pub_ticks = int(round(tm.control_rate_hz / f_pub))
    if abs(pub_ticks * f_pub - tm.control_rate_hz) > 1e-6 * tm.control_rate_hz:
        pub_ticks = 0  # publish instants not on every n-th tick: spread without them
    chunk_off = tick_offset(proc.flush_phase, ticks_per_chunk, pub_ticks)
    report_off = tick_offset(proc.flush_phase, ticks_per_report, pub_ticks)
    perf, now, stop = time.perf_counter, clock.now, proc.stop
    receive, publish, stamp = proc.receive, proc.publish_pose, arrival_stamp
    actuate, view = proc.actuate, proc.view
    wake = wake_offsets(proc.settings.rt_wake_rotate, len(proc.sim.cars), proc.car_index)
    n_wake = len(wake)
    k = first_tick - 1
    while k + 1 < n_ticks:
        k += 1
        t_k = k * dt
        delay = clock.seconds_until(t_k)
        skipped = 0
        if delay < -FROZEN_S:  # the computer was frozen (SIGSTOP, [[faults]] pause): skip ahead
            k_now = min(n_ticks - 1, int(math.floor(-delay / dt)) + k)
            skipped = k_now - k
            k, t_k = k_now, k_now * dt  # Car.tick moves the plant over the gap, input held
            delay = clock.seconds_until(t_k)
        delay += wake[k % n_wake]
        if delay > 0:
            if delay > LONG_SLEEP_S:
                stop.wait(delay)
            else:
                time.sleep(delay)
        t_now = now()
        c0 = perf()
        receive(t_k, stamp(t_now, t_k, tol))
        rec = car.tick(t_k, dt, substeps)
        if actuate is not None:
            actuate(t_k, rec)
        t_applied = now()
        if next_pub / f_pub <= t_k + pub_tol:
            publish(t_k, rec.y_meas)
            if view is not None:
                view(t_k, rec)
            next_pub = next_publish_index(t_k, f_pub)
        compute = perf() - c0
        proc.stale_ticks += rec.stale
        row = rec.row()
        if skewed:  # the table's time is the true run clock (ground truth for analysis)
            row = ((row[0] - offset) / rate, *row[1:])
        cars_rows.append(row)
        timing_rows.append((k, t_k, t_now - t_k, compute, t_applied - t_now, skipped))
        proc.t_last = t_k
        if (k + 1 + chunk_off) % ticks_per_chunk == 0:
            proc.flush_tables()
            cars_rows, timing_rows = proc.tables.cars, proc.tables.timing
        if (k + 1 + report_off) % ticks_per_report == 0:
            proc.periodic("running", rec)
        if stop.is_set():
            break
