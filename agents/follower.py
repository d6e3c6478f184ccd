"""The follower's runtime: the stale/rest/resume policy around any law tracking p_{k-1}(t - T).

``FollowerController(cfg, law)`` runs a control law (``agents.controller.Controller``; default:
the paper's eq. (22)-(25), ``agents.laws.gpi.GPIFollowerLaw``) on the reconstructed delayed
reference (``agents/delayed_reference.py``). Each tick it decides the mode from the tick's
``DelayedReference``, shifts the reference by the catch-up after a stop, hands the law the
tick's ``Target`` (or, in the safe stop, drives the car itself and lets the law observe it),
counts the guards the law flags and returns the ``ControlOutput``. The law's own velocity
estimate (``LawOutput.velocity``, ``Controller.velocity``) and heading (``Controller.heading``)
are what the safe stop starts from.

Stale / rest / resume policy (``ReconstructionOptions``, ``FollowerOptions``; rules in
``agents/outage.py``)
--------------------------------------------------------------------------------------------
The mode is decided at the start of each tick from the ``DelayedReference`` of this tick.

- Mode 0, track: the reference is fresh (a sample at or after t - T exists, in the same segment
  of the history: ``ReconstructionOptions.max_gap_s``).
- Mode 1, stale, while extrapolating (``ref.stale`` and ``ref.stale_for_s <= extrapolated_s``,
  at most ``max_extrapolation_s``): the law keeps running on the extrapolated reference; a fresh
  reference simply returns to mode 0 (the law never stopped). Counted in ``stale_ticks``.
- Mode 1 also while the reference is held (past the horizon) but its newest sample still
  advances within half of ``max_extrapolation_s`` (a link slower than T + horizon, not an
  outage): the
  law runs on the held point with reference rate 0 in v_hat (held, the point does not move
  between samples).
- In mode 1 with the law running, its tangential acceleration is clipped at a <= 0 (the speed
  never exceeds its value when the loss was noticed; the quadratic extrapolation of a circle
  would add 0.15 %), except within the staleness the link has recently shown and recovered from
  (late samples, remembered for ``LATE_MEMORY_S``) and on a slow link whose held reference still
  advances.
- The predecessor's liveliness token gone (``predecessor_lost``): not fresh whatever the
  history holds; the safe stop is entered at once, directly in rest (mode 2).
- Safe stop (``agents.outage.SafeStop``), entered once the reference is held and its newest sample
  has not advanced for half of ``max_extrapolation_s``, timed out, or absent: the law is disengaged
  (``Controller.hold``: it observes the stop's input) and the car keeps its current path
  (heading and curvature at the entry), dead-reckoned from its own commands. Mode 1 (stale,
  counted in ``stale_ticks``) while ``stale_for_s <= stale_timeout_s``: coast, a = 0. Mode 2
  (rest) afterwards: decelerate, a = -min(rest_decel, s / REST_TAU_S), w = kappa s, with
  s^2 |kappa| <= ``rest_lat_accel_mps2``. ``rest_entries`` counts the entries into mode 2.
  The speed never rises during the stop and never goes below 0. (Chasing the held point
  instead, as the first version did, reverses the car at the paper's speed.) The law's
  observer keeps running (``Controller.hold``); the law restarts at the resume.
- Resume (stopped and the reference fresh again): a catch-up (``agents.outage.CatchUp``) shifts
  the reference by an offset D(t) that puts it exactly on the car (position, dead-reckoned
  velocity) and decays to 0 as a quintic whose acceleration is at most
  ``catchup_accel_mps2``. The law restarts at zero error on the shifted reference
  (``Controller.restart``: the GPI law's observer at e2 = 0, z = 0 and its clutch from 0),
  ``resumes`` is counted and the tick runs in mode 0 on r + D. The reported ``ref_p`` /
  ``ref_dp`` are those of the shifted reference while the catch-up lasts.

:meth:`start` needs a valid reference (at least one sample in the history).

Per-tick ordering: ``agents/laws/gpi.py`` (module docstring); every law sees the same calls.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from agents.config import CarConfig
from agents.control_output import (
    MODE_REST,
    MODE_STALE,
    MODE_TRACK,
    ControlOutput,
    GuardCounters,
    step_input,
)
from agents.controller import Controller, Target
from agents.delayed_reference import DelayedReference
from agents.laws import make_law
from agents.outage import REST_TAU_S, CatchUp, SafeStop

__all__ = ["REST_TAU_S", "FollowerController"]
_TINY_SPEED = 1e-12  # m/s: below this a velocity has no usable direction
LATE_MEMORY_S = 5.0  # how long a recovered staleness counts as the link's lateness, s


class FollowerController:
    """The follower's runtime around its law (pure: no clock, no I/O).

    Parameters
    ----------
    cfg : CarConfig
        role "follower"; uses ``follower`` (the stop and catch-up bounds) and
        ``reconstruction`` (``stale_timeout_s``, ``max_extrapolation_s``) besides what its law
        reads.
    law : Controller or None
        The control law (None: ``agents.laws.make_law(cfg)``, the one ``cfg.controller`` names).

    Attributes
    ----------
    law : Controller
    guards : GuardCounters
    mode : int
        Mode of the last tick (0 track, 1 stale, 2 rest).
    """

    def __init__(self, cfg: CarConfig, law: Controller | None = None) -> None:
        if cfg.role != "follower":
            raise ValueError(f"FollowerController needs role 'follower', got {cfg.role!r}")
        if law is None:
            law = make_law(cfg)
        opts = cfg.follower  # options and ranges: checked by agents.config when cfg was built
        self.cfg = cfg
        self.law = law
        self.guards = GuardCounters()
        self.mode = MODE_TRACK
        self._target = Target()
        self._started = False
        self._timeout = float(cfg.reconstruction.stale_timeout_s)
        self._stop = SafeStop(opts.rest_decel_mps2, opts.rest_lat_accel_mps2)
        self._catchup_accel = float(opts.catchup_accel_mps2)
        self._catchup_speed = float(opts.catchup_speed_mps)
        self._catchup: CatchUp | None = None
        self._v_own = (0.0, 0.0)  # the law's own-velocity estimate (last tick), m/s
        self._s_fresh = math.inf  # |v_own| at the last fresh tick: the stop's speed cap, m/s
        self._horizon = float(cfg.reconstruction.max_extrapolation_s)
        self._newest: float | None = None  # newest sample time while stale, s (source clock)
        self._t_advanced = 0.0  # tick time at which it last advanced, s
        self._lost = False  # the predecessor's liveliness token is gone (predecessor_lost)
        self._stale_peak = 0.0  # largest stale_for_s of the current stale episode, s
        self._late_allow = 0.0  # largest staleness that ended fresh without a stop, s ...
        self._t_late = 0.0  # ... at this tick time, s (it decays with LATE_MEMORY_S)

    def predecessor_lost(self) -> None:
        """The predecessor's process is gone (its liveliness token vanished): from the next
        tick on the reference counts as not fresh and the car rests at once (no coast, no wait
        for the stale timeout) until :meth:`predecessor_back`."""
        self._lost = True

    def predecessor_back(self) -> None:
        """The predecessor's token is back: the usual freshness rules apply again (the old
        incarnation's samples end before the gap, so only new samples make it fresh)."""
        self._lost = False

    def predecessor_alive(self, alive: bool) -> None:
        """:meth:`predecessor_back` (True) or :meth:`predecessor_lost` (False)."""
        if alive:
            self.predecessor_back()
        else:
            self.predecessor_lost()

    @property
    def started(self) -> bool:
        """True after :meth:`start`."""
        return self._started

    @property
    def target(self) -> Target:
        """The ``Target`` of the last tick, as the law saw it (refilled every tick)."""
        return self._target

    @property
    def catchup(self) -> CatchUp | None:
        """The catch-up while it lasts (None otherwise)."""
        return self._catchup

    @property
    def catchup_offset(self) -> tuple[float, float]:
        """(0, 0): a follower's ``ControlOutput.ref_p`` is already the shifted reference."""
        return 0.0, 0.0

    def _heading_rad(self) -> float:
        dx, dy = self.law.heading()
        return math.atan2(dy, dx)

    # ------------------------------------------------------------------ engagement
    def engage(self, t_s: float, y_meas: np.ndarray, ref: DelayedReference | None) -> None:
        """First tick with a reference: :meth:`start`."""
        if ref is None:
            raise ValueError("FollowerController.engage needs the tick's reference")
        self.start(t_s, y_meas, ref)

    def start(self, t_s: float, y_meas: np.ndarray, ref: DelayedReference) -> None:
        """Engage at t_s: the law starts on the measurement (choice 3 for the GPI law).

        Parameters
        ----------
        t_s : float
            Engagement time, s (the clutch runs from here).
        y_meas : np.ndarray, shape (2,)
            Own measured position at t_s, m.
        ref : DelayedReference
            p_{k-1}(t_s - T); must be valid.
        """
        y = np.asarray(y_meas, dtype=np.float64)
        if y.shape != (2,) or not np.all(np.isfinite(y)):
            raise ValueError("FollowerController.start: y_meas must be finite, shape (2,)")
        if not math.isfinite(t_s):
            raise ValueError(f"FollowerController.start: t_s must be finite, got {t_s!r}")
        if not ref.valid:
            raise ValueError("FollowerController.start: no reference sample yet (ref.valid False)")
        self.law.start(float(t_s), y, self._target.set_reference(ref.p, ref.dp))
        self._started = True
        self.mode = MODE_TRACK

    def restart_at(self, t_s: float, heading_rad: float, position: np.ndarray) -> None:
        """:meth:`start_at_rest` now (a follower rests until its reference is fresh)."""
        self.start_at_rest(t_s, heading_rad, position)

    def start_at_rest(self, t_s: float, heading_rad: float,
                      position: np.ndarray | None = None) -> None:
        """Engage a restarted car standing still (``agents.car.Car.restart_at``) at position
        (m, (2,); None: the origin) with the given heading: the safe stop at speed 0; the first
        fresh reference resumes it through the catch-up from rest (``_resume``), as after a
        long outage."""
        if not (math.isfinite(t_s) and math.isfinite(heading_rad)):
            raise ValueError("FollowerController.start_at_rest: t_s and heading must be finite")
        pos = np.zeros(2) if position is None else np.asarray(position, dtype=np.float64)
        self.law.restart(float(t_s), pos, (0.0, 0.0), float(heading_rad))
        self._stop.enter(0.0, heading_rad)
        self._started = True
        self.mode = MODE_REST

    def resync(self, t_s: float, y_meas: np.ndarray, velocity: np.ndarray,
               heading_rad: float, ref: DelayedReference | None) -> None:
        """Re-engage after the car's computer was frozen (``agents.car.Car.tick``): the law's
        estimates are stale, the car kept driving under the held input. The law does not
        integrate over the gap; the car's velocity (m/s, shape (2,), its odometry) replaces its
        own estimate. Stopping: the stop goes on from that speed. Tracking a fresh reference:
        the catch-up from the car's state onto it (as :meth:`_resume`, with
        D'(t0) = velocity - r'(t0)). Otherwise the next :meth:`step` applies the stale policy."""
        if ref is None:
            raise ValueError("FollowerController.resync needs the tick's reference")
        y = np.asarray(y_meas, dtype=np.float64)
        vx, vy = (float(c) for c in np.asarray(velocity, dtype=np.float64))
        if y.shape != (2,) or not all(map(math.isfinite, (vx, vy, *y.tolist()))):
            raise ValueError("FollowerController.resync: y_meas and velocity must be finite")
        self._v_own = (vx, vy)
        self.law.resync(float(t_s), y, (vx, vy), float(heading_rad))
        s = math.hypot(vx, vy)
        if self._stop.active:
            self._stop.enter(s, self._heading_rad())
        elif ref.valid and not ref.stale and not self._lost and ref.extrapolated_s == 0.0:
            self._catchup = CatchUp.plan(t_s, y - ref.p, np.array((vx, vy)) - ref.dp,
                                         self._catchup_accel, speed_max_mps=self._catchup_speed)
            self.law.restart(float(t_s), y, (vx, vy), None)
            self.mode = MODE_TRACK

    # ------------------------------------------------------------------------ tick
    def step(
        self, t_s: float, dt_s: float, y_meas: np.ndarray, ref: DelayedReference | None,
        ref_accel: tuple[float, float] | None = None,
    ) -> ControlOutput:
        """One control tick (ordering as in ``agents/laws/gpi.py``).

        Parameters
        ----------
        t_s : float
            Tick time t_k, s (strictly increasing).
        dt_s : float
            Planned hold of u_k, s (> 0).
        y_meas : np.ndarray, shape (2,)
            Own measured position at t_k, m.
        ref : DelayedReference
            ``ReferenceHistory.evaluate(t_k - T)``.
        ref_accel : (float, float) or None
            p''_{k-1} of the same fit (``ReferenceHistory.acceleration_at``) at t_k - T + dt/2,
            m/s^2, when the law asks for it (``Controller.needs_acceleration``); None: none.

        Returns
        -------
        ControlOutput
            u_k = (a m/s^2, w rad/s), the law's estimates, the mode and guard flags.
        """
        if ref is None:
            raise ValueError("FollowerController.step needs the tick's reference")
        y = step_input("FollowerController", self._started, dt_s, y_meas)
        law = self.law
        law.advance(t_s)
        # Mode (policy: module docstring and agents/outage.py).
        g = self.guards
        fresh = ref.valid and not ref.stale and not self._lost
        held = ref.stale and ref.stale_for_s > ref.extrapolated_s
        if fresh:
            self._newest = None
            if self._stale_peak > 0.0 and not self._stop.active:
                # that staleness ended fresh: lateness of the link, remembered for a while
                allow = self._late_allow * math.exp(-(t_s - self._t_late) / LATE_MEMORY_S)
                self._late_allow, self._t_late = max(allow, self._stale_peak), float(t_s)
            self._stale_peak = 0.0
        else:
            self._stale_peak = max(self._stale_peak, ref.stale_for_s)
            newest = ref.t_query_s - ref.stale_for_s
            if self._newest is None or newest > self._newest:
                if self._newest is not None:  # samples still arrive: a slow link, no outage
                    self._s_fresh = math.inf
                self._newest = newest
                self._t_advanced = float(t_s)
        if self._stop.active:
            # Resume only on a reference inside the samples: a query before the oldest sample
            # (a restarted car's first samples) is a backward extrapolation, not fresh data.
            if not fresh or ref.extrapolated_s > 0.0:
                return self._stop_tick(t_s, y, ref, dt_s)
            self._resume(t_s, y, ref)
        elif not fresh and (self._lost or not ref.valid or ref.stale_for_s > self._timeout or (
                held and t_s - self._t_advanced > 0.5 * self._horizon)):
            vx, vy = self._v_own  # the car's own velocity: its speed and heading
            s0 = math.hypot(vx, vy)
            th = math.atan2(vy, vx) if s0 > _TINY_SPEED else self._heading_rad()
            self._stop.enter(s0, th, self._s_fresh)
            return self._stop_tick(t_s, y, ref, dt_s)
        self.mode = MODE_TRACK if fresh else MODE_STALE
        if not fresh:
            g.stale_ticks += 1
        cu = self._catchup
        if cu is not None:
            if cu.done(t_s):
                self._catchup = None
            else:
                ref = self._shifted(t_s, ref, cu)
        tg = self._target.set_reference(ref.p, ref.dp)
        tg.shifted = self._catchup is not None
        tg.held = held
        tg.interior = fresh and ref.extrapolated_s == 0.0
        if ref_accel is not None:
            tg.ddpx, tg.ddpy = ref_accel
        # Outage, before the stop: never speed up on the extrapolated reference (the quadratic
        # extrapolation of a circle would, by 0.15 %): a <= 0, so the true speed never exceeds
        # its value when the loss was noticed. Staleness no longer than the link has shown and
        # recovered from before (_late_allow: late samples, not a fault) runs the law unclipped.
        tg.no_speed_up = (not fresh and math.isfinite(self._s_fresh)
                          and ref.stale_for_s
                          > self._late_allow * math.exp(-(t_s - self._t_late) / LATE_MEMORY_S))
        out = law.control(t_s, dt_s, y, tg)
        if out.guard_s_min:
            g.s_min += 1
        if out.guard_reversal:
            g.reversal += 1
        u = out.u
        if tg.no_speed_up and u[0] > 0.0:  # a law that ignored the rule
            u[0] = 0.0
        if not held:  # held, an estimate relative to the reference just lost its rate
            self._v_own = out.velocity
            self._stop.observe_command(out.speed_mps, float(u[1]), dt_s)
        if fresh:
            self._s_fresh = math.hypot(*self._v_own)
        return ControlOutput(
            u=u, e_hat=out.e_hat, e2_hat=out.e2_hat, z1=out.z1, ref_p=ref.p, ref_dp=ref.dp,
            c=out.c, mode=self.mode, guard_s_min=out.guard_s_min,
            guard_reversal=out.guard_reversal, shifted=tg.shifted, extra=out.extra,
        )

    @staticmethod
    def _shifted(t_s: float, ref: DelayedReference, cu: CatchUp) -> DelayedReference:
        """The catch-up reference r + D, r' + D' (agents/outage.py)."""
        dx, dy, ddx, ddy = cu.offset(t_s)
        p = ref.p.tolist()
        dp = ref.dp.tolist()
        return replace(ref, p=np.array((p[0] + dx, p[1] + dy)),
                       dp=np.array((dp[0] + ddx, dp[1] + ddy)))

    def _resume(self, t_s: float, y: np.ndarray, ref: DelayedReference) -> None:
        """Fresh again after a stop: plan the catch-up, restart the law on it."""
        vx, vy = self._stop.velocity()
        self._stop.leave()
        d0 = y - ref.p
        dd0 = np.array((vx, vy)) - ref.dp
        self._catchup = CatchUp.plan(t_s, d0, dd0, self._catchup_accel,
                                     speed_max_mps=self._catchup_speed)
        self.law.restart(float(t_s), y, (vx, vy), None)
        self.guards.resumes += 1
        self.mode = MODE_TRACK

    def _stop_tick(self, t_s: float, y: np.ndarray, ref: DelayedReference,
                   dt_s: float) -> ControlOutput:
        """One tick of the safe stop: coast (mode 1) until the timeout, then rest (mode 2)."""
        stop = self._stop
        resting = self._lost or (not ref.valid) or ref.stale_for_s > self._timeout
        if resting and self.mode != MODE_REST:
            self.guards.rest_entries += 1
        self.mode = MODE_REST if resting else MODE_STALE
        if not resting:
            self.guards.stale_ticks += 1
        self._catchup = None
        th = stop.heading_rad
        moving = ref.valid and ref.stale_for_s <= ref.extrapolated_s  # reference still moving
        vx, vy = self.law.velocity(ref.dp if moving else None)
        a, w = stop.command(resting, dt_s, vx * math.cos(th) + vy * math.sin(th))
        th = stop.heading_rad
        s = stop.speed_mps
        tg = self._target.set_reference(ref.p, ref.dp)
        out = self.law.hold(t_s, y, tg, (a, w), s, (math.cos(th), math.sin(th)))
        return ControlOutput(
            u=np.array([a, w]), e_hat=out.e_hat, e2_hat=out.e2_hat, z1=out.z1, ref_p=ref.p,
            ref_dp=ref.dp, c=0.0, mode=self.mode, extra=out.extra,
        )
