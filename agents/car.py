"""One whole car without a clock: plant, sensor, controller and (followers) reference history.

The same object runs inside a car process (``formation/process/car.py``, which owns the clock)
and in the one-process harness (``agents/harness.py``). Everything it needs comes in as
arguments: the tick time, the hold interval, the received samples. It never reads a clock.

Tick (``agents/leader.py`` gives the ordering; the follower uses the same one):

1. If t_s is later than the time the plant has reached (a late tick: the computer was frozen),
   the plant is first advanced with the input still held (the zero-order hold lasts until a new
   input is applied), and the controller re-engages from the car's odometry (speed and
   heading) through the catch-up, instead of from estimates that are stale by the gap
   (``LeaderController.resync``, ``FollowerController.resync``).
2. Measure y_k = sensor(true position at t_k).
3. Follower: ref = history.evaluate(t_k - T) (and, when its law asks for it, the fit's
   p''_{k-1}); u_k = controller.step(t_k, dt, y_k, ref), the runtime of the car's role
   (``agents/leader.py``, ``agents/follower.py``) around its law (``agents.laws.make_law``: the
   one ``cfg.controller.law`` names). The first tick after :meth:`Car.start` also engages the
   controller with y_k (one measurement per tick). A follower that has no sample of its
   predecessor yet keeps driving its pre-roll line (u = 0, mode stale, counted in
   ``stale_ticks``) and engages at the first tick that has one.
4. Apply u_k (the plant's limits act and are counted) and integrate the plant to t_k + dt.

Divergence (``agents.config.DivergenceOptions``): before step 3 the car checks that its state
is finite and its speed |v| within ``max_speed_mps``; after step 3, in mode track, that the
measured error to the reference the law tracked this tick (``ControlOutput.ref_p``: follower
p_{k-1}(t_k - T), or its catch-up shift after a stop; leader p*(t_k), plus its catch-up
offset after a restart) is within
``max_error_m`` (a stopped or stale follower is not judged on its error: it is meant to fall
behind). A law that fails on a runaway estimate (ValueError) counts as diverged too. From then
on (``diverged_at_s``, ``diverged_reason``) the controller is no longer called and the car
brakes at ``stop_decel_mps2`` to v = 0 with w = 0 (mode 3, clutch 0), then stays at rest.

The :class:`TickRecord` carries the telemetry columns for the state at the start of the tick:
the runtime's (``TELEMETRY_SCHEMA`` declares each one: name, unit, meaning, dtype), then the
law's own (``Controller.columns``, declared by the law's ``schema`` where it has one;
:func:`telemetry_columns`, :func:`telemetry_schema`).

Pre-roll (choice 4, flying start): before t = 0 the car drives straight at its initial speed and
heading (``agents.plant.preroll_state``) and ends exactly at ``cfg.initial`` at t = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from agents.config import CarConfig, InitialState
from agents.control_output import MODE_DIVERGED, MODE_STALE, MODE_TRACK, ControlOutput
from agents.delayed_reference import (
    DelayedReference,
    InsertOutcome,
    PositionSample,
    ReferenceHistory,
)
from agents.follower import FollowerController
from agents.laws import law_class, law_columns, law_schema, make_law
from agents.laws.gpi_truth import NAN_TRUTH, observer_truth, truth_columns, truth_schema
from agents.leader import LeaderController
from agents.plant import Plant, PositionSensor, preroll_state
from agents.references import Reference
from linklog.column import Column, column_names

#: The runtime's telemetry columns (one row per control tick, the state at its start), declared
#: once: the order of `TickRecord.row`, before the law's own. ``formation/rundir`` stores them
#: as ``cars/<id>.parquet``.
TELEMETRY_SCHEMA: tuple[Column, ...] = (
    Column("t_s", "s", "run-clock time of the tick (the true run clock, also for a car with a "
           "clock offset)"),
    Column("x_m", "m", "true position, x"),
    Column("y_m", "m", "true position, y"),
    Column("theta_rad", "rad", "true heading"),
    Column("v_mps", "m/s", "true speed"),
    Column("x_meas_m", "m", "measured position (with sensor noise), x"),
    Column("y_meas_m", "m", "measured position (with sensor noise), y"),
    Column("e1x_hat", "m", "observer estimate of the tracking error e1, x (the leader's "
           "observer on position: of the position)"),
    Column("e1y_hat", "m", "observer estimate of the tracking error e1, y"),
    Column("e2x_hat", "m/s", "observer estimate of the error rate e2, x"),
    Column("e2y_hat", "m/s", "observer estimate of the error rate e2, y"),
    Column("z1x", "m/s^2", "observer estimate of the disturbance z1, x"),
    Column("z1y", "m/s^2", "observer estimate of the disturbance z1, y"),
    Column("a_mps2", "m/s^2", "commanded acceleration v'"),
    Column("w_radps", "rad/s", "commanded turn rate w"),
    Column("ref_x_m", "m", "reference used, x: p* for the leader, the reconstructed "
           "p_{k-1}(t - T) for a follower"),
    Column("ref_y_m", "m", "reference used, y"),
    Column("ref_dx_mps", "m/s", "velocity of the reference used, x"),
    Column("ref_dy_mps", "m/s", "velocity of the reference used, y"),
    Column("clutch", "1", "the clutch c(t), 0 to 1"),
    Column("mode", "", "0 track, 1 stale, 2 rest, 3 diverged", "int64"),
    Column("stale", "", "1 when the reference was stale this tick", "int64"),
    Column("guard_s_min", "", "1 when the speed used to build M was raised to s_min", "int64"),
    Column("guard_reversal", "", "1 when the commanded motion would have reversed the car",
           "int64"),
    Column("guard_saturation", "", "1 when a plant limit acted this tick", "int64"),
    Column("catchup", "", "1 while a catch-up (after an outage, a restart or a frozen computer) "
           "shifts the reference the law tracks", "int64"),
)
TELEMETRY_COLUMNS: tuple[str, ...] = column_names(TELEMETRY_SCHEMA)
#: Integer-valued telemetry columns (0/1 flags and the mode): the int64 ones of the schema.
FLAG_COLUMNS: tuple[str, ...] = tuple(c.name for c in TELEMETRY_SCHEMA if c.dtype == "int64")
_TIME_TOL_S = 1e-9


def telemetry_columns(cfg: CarConfig, truth: bool = False) -> tuple[str, ...]:
    """A car's telemetry columns: ``TELEMETRY_COLUMNS``, then its law's own, then (``truth``,
    a GPI law) its observer's truth (``agents.laws.gpi_truth.TRUTH_COLUMNS``)."""
    extra = truth_columns(law_class(cfg)) if truth else ()
    return TELEMETRY_COLUMNS + law_columns(cfg) + extra


def telemetry_schema(cfg: CarConfig, truth: bool = False) -> tuple[Column | str, ...]:
    """A car's telemetry columns as declared (the writer's input): ``TELEMETRY_SCHEMA``, then its
    law's own (``agents.laws.law_schema``: a bare name where the law declares none), then
    (``truth``, a GPI law) its observer's truth (``agents.laws.gpi_truth.TRUTH_SCHEMA``)."""
    extra = truth_schema(law_class(cfg)) if truth else ()
    return TELEMETRY_SCHEMA + law_schema(cfg) + extra


@dataclass(frozen=True, slots=True)
class TickRecord:
    """One control tick of one car (the telemetry row; the state at the start of the tick).

    Attributes
    ----------
    t_s : float
        Tick time t_k, s.
    state : np.ndarray, shape (4,)
        True (x m, y m, theta rad, v m/s) at t_k.
    y_meas : np.ndarray, shape (2,)
        Measured position at t_k, m.
    out : ControlOutput
        The controller's output (commanded u, estimates, reference, clutch, mode, guard flags).
    u_applied : np.ndarray, shape (2,)
        The input the plant applied over the tick (after its limits).
    stale : bool
        The reference was stale this tick (followers; always False for the leader).
    saturated : bool
        A plant limit acted this tick.
    truth : tuple of float
        The observer's truth (``Car(truth=True)`` and a GPI law; else empty).
    """

    t_s: float
    state: np.ndarray
    y_meas: np.ndarray
    out: ControlOutput
    u_applied: np.ndarray
    stale: bool
    saturated: bool
    truth: tuple[float, ...] = ()

    def row(self) -> tuple[float, ...]:
        """The telemetry row in :func:`telemetry_columns` order (a, w are the *commanded*
        input)."""
        o = self.out
        return (
            self.t_s, *self.state.tolist(), *self.y_meas.tolist(), *o.e_hat.tolist(),
            *o.e2_hat.tolist(), *o.z1.tolist(), *o.u.tolist(), *o.ref_p.tolist(),
            *o.ref_dp.tolist(), o.c, float(o.mode), float(self.stale), float(o.guard_s_min),
            float(o.guard_reversal), float(self.saturated), float(o.shifted), *o.extra,
            *self.truth,
        )


class Car:
    """A leader or a follower: plant + sensor + controller (+ reference history).

    Parameters
    ----------
    cfg : CarConfig
        ``cfg.initial`` must be resolved (the harness or the launcher applies the offset rule).
    reference : Reference or None
        p*(t) for a leader (required); ignored (may be None) for a follower.
    rng : np.random.Generator or None
        The sensor's noise source (required when ``cfg.sensor_noise_std_m > 0``).
    body : Plant or None
        The body hook: what the car measures and moves. None (the simulated path): its own
        ``Plant`` at ``cfg.initial``. Another body (a robot's, ``formation/ros2/body.py``) keeps
        the same interface: ``state`` is what the car measures at the tick, ``advance`` applies
        the limits and takes the input; the car neither replaces it at a restart nor integrates.
    truth : bool
        Record the true value of what the law's observer estimates beside it (a GPI law:
        ``agents/laws/gpi_truth.py``): in one process and on the virtual clock.

    Attributes
    ----------
    plant : Plant
    sensor : PositionSensor
    controller : LeaderController | FollowerController
        The runtime of the car's role around its law (``controller.law``).
    history : ReferenceHistory or None
        The predecessor's samples (followers only).
    columns : tuple of str
        The car's telemetry columns (:func:`telemetry_columns`).
    """

    def __init__(
        self, cfg: CarConfig, reference: Reference | None, rng: np.random.Generator | None,
        *, body: Plant | None = None, truth: bool = False,
    ) -> None:
        if cfg.initial is None:
            raise ValueError(f"Car {cfg.car_id!r}: cfg.initial must be resolved (offset rule)")
        self.cfg = cfg
        self.car_id = cfg.car_id
        self.is_leader = cfg.role == "leader"
        self._own_plant = body is None
        self.plant = Plant(cfg.initial, cfg.limits) if body is None else body
        self.sensor = PositionSensor(cfg.sensor_noise_std_m, rng)
        self.history: ReferenceHistory | None
        self.controller: LeaderController | FollowerController
        if self.is_leader:
            if reference is None:
                raise ValueError(f"Car {cfg.car_id!r}: a leader needs a reference")
            self.controller = LeaderController(cfg, reference, make_law(cfg))
            self.history = None
        elif cfg.role == "follower":
            if cfg.follows is None:
                raise ValueError(f"Car {cfg.car_id!r}: a follower needs cfg.follows")
            self.controller = FollowerController(cfg, make_law(cfg))
            self.history = ReferenceHistory(cfg.reconstruction)
        else:
            raise ValueError(f"Car {cfg.car_id!r}: unknown role {cfg.role!r}")
        law = self.controller.law
        self._truth = bool(truth) and bool(truth_columns(law))
        self._nan_truth = NAN_TRUTH if self._truth else ()
        self.columns = (TELEMETRY_COLUMNS + tuple(law.columns)
                        + (truth_columns(law) if self._truth else ()))
        self._nan_extra = (math.nan,) * len(law.columns)
        # the follower's fit acceleration, when its law asks for it
        self._wants_acc = self.history is not None and bool(law.needs_acceleration)
        self._delay = float(cfg.delay_s)
        self._last_record: TickRecord | None = None
        div = cfg.divergence
        for name in ("max_error_m", "max_speed_mps", "stop_decel_mps2"):
            v = getattr(div, name)
            if not (v > 0.0):
                raise ValueError(f"Car {cfg.car_id!r}: divergence.{name} must be > 0, got {v!r}")
        self._max_err = float(div.max_error_m)
        self._max_speed = float(div.max_speed_mps)
        self._stop_decel = float(div.stop_decel_mps2)
        self.diverged_at_s: float | None = None
        self.diverged_reason = ""
        self._t: float | None = None  # time the plant state refers to (after start)
        self._t0: float | None = None
        self._engaged = False
        self._t_meas = math.nan
        self._y_meas = np.zeros(2)
        self._u_held = np.zeros(2)
        self.resyncs = 0  # re-engagements after a frozen computer (_resync)

    # ------------------------------------------------------------------------- pre-roll
    def preroll_position(self, t_s: float) -> np.ndarray:
        """True position on the straight pre-roll at t_s <= 0, m, shape (2,)."""
        return preroll_state(cast(InitialState, self.cfg.initial), t_s)[:2]  # resolved: __init__

    # ------------------------------------------------------------------------ lifecycle
    def start(self, t0_s: float = 0.0) -> None:
        """Engage the controller at t0_s (>= 0; the plant is at ``cfg.initial`` at t = 0).

        A t0 > 0 keeps the car on the straight pre-roll line until t0 (input held at 0).
        """
        if not (math.isfinite(t0_s) and t0_s >= 0.0):
            raise ValueError(f"Car.start: t0_s must be finite and >= 0, got {t0_s!r}")
        if self._t0 is not None:
            raise ValueError("Car.start called twice")
        self._t0 = float(t0_s)
        self._t = 0.0
        if t0_s > 0.0:
            self.plant.advance(self._u_held, t0_s, max(1, int(math.ceil(t0_s / 1e-3))))
            self._t = float(t0_s)

    def restart_at(self, t0_s: float, x_m: float, y_m: float, theta_rad: float) -> None:
        """Start a restarted car's new computer at t0_s (s) instead of :meth:`start`: the car
        stands where its old computer died, (x_m, y_m, theta_rad), at speed 0. A follower engages
        at rest and rejoins through the catch-up (``FollowerController.start_at_rest``); a
        leader engages at its first tick, on that tick's measurement, with the catch-up onto its
        own reference (``LeaderController.start_at_rest``)."""
        if self._t0 is not None:
            raise ValueError("Car.restart_at after start")
        if not all(map(math.isfinite, (t0_s, x_m, y_m, theta_rad))):
            raise ValueError("Car.restart_at: t0_s and the pose must be finite")
        if self._own_plant:  # another body is where it is
            self.plant = Plant(InitialState(float(x_m), float(y_m), float(theta_rad), 0.0),
                               self.cfg.limits)
        self._t0 = self._t = float(t0_s)
        self._t_meas = math.nan
        self.controller.restart_at(float(t0_s), float(theta_rad),
                                   np.array((float(x_m), float(y_m))))
        self._engaged = self.controller.started  # a leader engages at its first tick

    @property
    def started(self) -> bool:
        """True after :meth:`start`."""
        return self._t0 is not None

    @property
    def time_s(self) -> float | None:
        """The time the plant's state refers to, s (None before :meth:`start`)."""
        return self._t

    def receive(self, sample: PositionSample) -> InsertOutcome:
        """Insert one of the predecessor's samples into the history (followers only)."""
        if self.history is None:
            raise ValueError(f"Car {self.car_id!r}: a leader does not receive samples")
        return self.history.insert(sample)

    def predecessor_alive(self, alive: bool) -> None:
        """The predecessor's process vanished (False: rest at once, ``agents/follower.py``
        ``predecessor_lost``) or is back (True). Followers only; ignored by a leader."""
        self.controller.predecessor_alive(alive)

    # ----------------------------------------------------------------------------- tick
    def tick(self, t_s: float, dt_s: float, substeps: int = 1) -> TickRecord:
        """Measure, control, apply and integrate to t_s + dt_s.

        Parameters
        ----------
        t_s : float
            Tick time, s (>= the time the plant has reached; a later time is caught up with
            the previous input held).
        dt_s : float
            Hold interval of this tick's input, s (> 0).
        substeps : int
            RK4 steps over dt_s.

        Returns
        -------
        TickRecord
        """
        if self._t is None:
            raise ValueError("Car.tick called before start")
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"Car.tick: dt_s must be finite and > 0, got {dt_s!r}")
        gap = t_s - self._t
        if gap < -_TIME_TOL_S:
            raise ValueError(f"Car.tick: t_s = {t_s} precedes the plant time {self._t}")
        frozen = gap > _TIME_TOL_S and self._engaged
        if gap > _TIME_TOL_S:  # late tick: the previous input is still held
            self.plant.advance(self._u_held, gap, substeps)
        state = self.plant.state
        y = self.sensor.measure(state[:2])
        self._t_meas = float(t_s)
        self._y_meas = y
        stale = False
        hist = self.history
        ref_now = None if hist is None else hist.evaluate(t_s - self._delay)
        if frozen and self.diverged_at_s is None:
            self._resync(t_s, state, y, ref_now)
        if self.diverged_at_s is None:
            self._check_state(t_s, state, y)
        if self.diverged_at_s is not None:
            return self._stop_tick(t_s, dt_s, substeps, state, y, ref_now)
        try:
            out, stale = self._control(t_s, dt_s, substeps, y, ref_now)
        except ValueError as exc:  # the law failed on a runaway estimate: the car diverged
            self._declare(t_s, f"controller: {str(exc).splitlines()[0]}")
            return self._stop_tick(t_s, dt_s, substeps, state, y, ref_now)
        if out is None:  # coasting before the first sample (the plant was advanced)
            return cast(TickRecord, self._last_record)  # _control set it
        if out.mode == MODE_TRACK:  # the error envelope, on the reference the law tracked
            rx, ry = float(out.ref_p[0]), float(out.ref_p[1])
            # the leader's telemetry has p*; its law tracks p* + its restart catch-up (a
            # follower's ref_p is the shifted reference: its offset is 0)
            dx, dy = self.controller.catchup_offset
            rx, ry = rx + dx, ry + dy
            e = math.hypot(float(y[0]) - rx, float(y[1]) - ry)
            if not (e <= self._max_err):
                self._declare(t_s, f"tracking error {e:.3g} m > {self._max_err:g} m")
                return self._stop_tick(t_s, dt_s, substeps, state, y, ref_now)
        saturated = self.plant.advance(out.u, dt_s, substeps)
        self._u_held = self.plant.last_applied
        if saturated:  # anti-windup: the law's observer takes the input the plant applied
            ua = self._u_held.tolist()
            self.controller.law.limited((ua[0], ua[1]))
        self._t = float(t_s) + float(dt_s)
        truth = self._truth_of(t_s, dt_s, state, out, ref_now) if self._truth else ()
        return TickRecord(t_s, state, y, out, self._u_held, stale, saturated, truth)

    def _truth_of(self, t_s: float, dt_s: float, state: np.ndarray, out: ControlOutput,
                  ref: DelayedReference | None) -> tuple[float, ...]:
        """The observer's truth of this tick (``agents/laws/gpi_truth.py``; the plant has just
        been advanced to t_s + dt_s)."""
        held = False
        acc = (0.0, 0.0)
        ctl = self.controller
        if isinstance(ctl, LeaderController):  # p*' over the hold: its mean acceleration
            d0, d1 = ctl.target.dp.tolist(), ctl.reference.evaluate(t_s + dt_s).dp.tolist()
            acc = ((d1[0] - d0[0]) / dt_s, (d1[1] - d0[1]) / dt_s)
        elif self.history is not None and ref is not None and ref.valid:
            # the cached fit of this tick's evaluate: its mean over the hold (ZOH-exact)
            acc = self.history.acceleration_at(ref.t_query_s + 0.5 * dt_s)
            held = ref.stale and ref.stale_for_s > ref.extrapolated_s
        x, y, th, v = state.tolist()
        _, _, th1, v1 = self.plant.state.tolist()
        b = (float(out.extra[0]), float(out.extra[1]))
        return observer_truth(ctl.law, (x, y, th, v), (v1 * math.cos(th1), v1 * math.sin(th1)),
                              dt_s, ctl.target, b, acc, held)

    def _resync(self, t_s: float, state: np.ndarray, y: np.ndarray,
                ref: DelayedReference | None) -> None:
        """The computer ran again after a gap (frozen: SIGSTOP, a ``[[faults]]`` pause): its
        controller re-engages from the car's odometry, its speed and heading (what a restart
        reads from the state file), instead of from estimates that are stale by the gap."""
        th, v = float(state[2]), float(state[3])
        vel = np.array((v * math.cos(th), v * math.sin(th)))
        self.resyncs += 1
        self.controller.resync(t_s, y, vel, th, ref)

    def _control(
        self, t_s: float, dt_s: float, substeps: int, y: np.ndarray,
        ref: DelayedReference | None,
    ) -> tuple[ControlOutput | None, bool]:
        """Step 3 of the tick: (the controller's output, stale); (None, True) while coasting."""
        ctl = self.controller
        if ref is not None and not self._engaged and not ref.valid:
            # No sample of the predecessor yet (a link slower than the pre-roll, a late
            # predecessor): keep driving the pre-roll line, input held at zero, flagged
            # stale and counted, and engage at the first tick that has a reference.
            ctl.guards.stale_ticks += 1
            out = self._coast_output(ref)
            state = self.plant.state
            saturated = self.plant.advance(out.u, dt_s, substeps)
            self._u_held = self.plant.last_applied
            self._t = float(t_s) + float(dt_s)
            self._last_record = TickRecord(t_s, state, y, out, self._u_held, True, saturated,
                                           self._nan_truth)
            return None, True
        if not self._engaged:  # the first tick (a restarted leader: its catch-up from rest)
            ctl.engage(t_s, y, ref)
            self._engaged = True
        acc = None
        hist = self.history
        if self._wants_acc and hist is not None and ref is not None and ref.valid:
            # the held input's mean over [t_k, t_k + dt] is p''(t_k + dt/2 - T) (ZOH-exact)
            acc = hist.acceleration_at(ref.t_query_s + 0.5 * dt_s)
        out = ctl.step(t_s, dt_s, y, ref, acc)
        return out, ref is not None and ref.stale

    @property
    def diverged(self) -> bool:
        """True once the car has left its envelope (latched)."""
        return self.diverged_at_s is not None

    def halt(self, t_s: float, why: str) -> None:
        """Bring the car to rest from outside, as a divergence does (latched, ``why`` in
        ``diverged_reason``): its body lost what it measures (a stale odometry stream)."""
        if self.diverged_at_s is None:
            self._declare(t_s, why)

    def _declare(self, t_s: float, why: str) -> None:
        self.diverged_at_s = float(t_s)
        self.diverged_reason = why

    def _check_state(self, t_s: float, state: np.ndarray, y: np.ndarray) -> None:
        """Before the law: a finite state and measurement, |v| within the envelope."""
        sx, sy, th, v = state.tolist()
        yx, yy = y.tolist()
        if not all(map(math.isfinite, (sx, sy, th, v, yx, yy))):
            self._declare(t_s, "state not finite")
        elif abs(v) > self._max_speed:
            self._declare(t_s, f"speed {abs(v):.3g} m/s > {self._max_speed:g} m/s")

    def _stop_tick(
        self, t_s: float, dt_s: float, substeps: int, state: np.ndarray, y: np.ndarray,
        ref: DelayedReference | None,
    ) -> TickRecord:
        out = self._stop_output(state, ref, dt_s)
        saturated = self.plant.advance(out.u, dt_s, substeps)
        self._u_held = self.plant.last_applied
        self._t = float(t_s) + float(dt_s)
        return TickRecord(t_s, state, y, out, self._u_held, False, saturated, self._nan_truth)

    def _stop_output(
        self, state: np.ndarray, ref: DelayedReference | None, dt_s: float
    ) -> ControlOutput:
        """Brake to rest: a = -sign(v) min(stop_decel, |v| / dt), w = 0 (v = 0 after the last
        tick of braking, then a = 0)."""
        v = float(state[3])
        a = 0.0
        if math.isfinite(v) and v != 0.0:
            a = -math.copysign(min(self._stop_decel, abs(v) / dt_s), v)
        z = np.zeros(2)
        rp = ref.p if ref is not None else z
        rdp = ref.dp if ref is not None else z
        return ControlOutput(
            u=np.array([a, 0.0]), e_hat=z, e2_hat=z, z1=z, ref_p=rp, ref_dp=rdp, c=0.0,
            mode=MODE_DIVERGED, guard_s_min=False, guard_reversal=False, extra=self._nan_extra,
        )

    def _coast_output(self, ref: DelayedReference) -> ControlOutput:
        """Zero input while no reference exists (mode stale; estimates and reference zero)."""
        z = np.zeros(2)
        return ControlOutput(
            u=z, e_hat=z, e2_hat=z, z1=z, ref_p=ref.p, ref_dp=ref.dp, c=0.0, mode=MODE_STALE,
            guard_s_min=False, guard_reversal=False, extra=self._nan_extra,
        )

    # ------------------------------------------------------------------------- publishing
    def measured_position(self, t_s: float) -> np.ndarray:
        """Measured position at t_s for publishing, m, shape (2,).

        Before the controller is engaged (t_s < t0): the pre-roll position plus sensor noise.
        At the time of the last tick: that tick's measurement (one sensor reading per tick).
        At the plant's current time: a new measurement.
        """
        if self._t0 is None or t_s < self._t0 - _TIME_TOL_S:
            if t_s > _TIME_TOL_S:
                raise ValueError(f"measured_position: t_s = {t_s} > 0 before start")
            return self.sensor.measure(self.preroll_position(min(t_s, 0.0)))
        if abs(t_s - self._t_meas) <= _TIME_TOL_S:
            return self._y_meas.copy()
        if self._t is not None and abs(t_s - self._t) <= _TIME_TOL_S:
            self._t_meas = float(t_s)
            self._y_meas = self.sensor.measure(self.plant.position)
            return self._y_meas.copy()
        raise ValueError(
            f"measured_position: t_s = {t_s} is neither the last tick ({self._t_meas}) nor the "
            f"plant time ({self._t})"
        )

    # ---------------------------------------------------------------------------- counters
    def guards(self) -> dict[str, int]:
        """Guard counters (``GuardCounters`` as a dict; ``saturation`` from the plant)."""
        d = self.controller.guards.as_dict()
        d["saturation"] = int(self.plant.saturations)
        return d

    def history_outcomes(self) -> dict[str, int]:
        """Reference-history insert outcomes (empty for the leader)."""
        return {} if self.history is None else self.history.counters
