"""Eq. (22)-(25), (28), (29): the follower's GPI controller tracking p_{k-1}(t - T).

Per axis, with r = p_{k-1}(t - T) and r' = p'_{k-1}(t - T) reconstructed from the predecessor's
samples (``agents/delayed_reference.py``) and the clutch c = clutch(t - t_c, eps):

    e      = y - r                       measured tracking error (y: own measured position)
    e2s    = c e2_hat,  z1s = c z1       clutched estimates (28), (29)
    v_hat  = e2s + r'                    eq. (23)
    a_vec  = -z1s - k1 e2s - k0 e        eq. (22)
    u      = (a, w) = M_inv(v_g) a_vec,  v_g = guarded v_M

Deviation: eq. (23) as extracted reads x_hat_F' = e2xus + x*_L'(t - T); the star and the
subscript are typos (equations.md, "Fixes"). The hatted symbols in M are velocity estimates.

The observers (25) run on e per axis with b = [M(v_g) u]_axis = a_vec (the same M in the law and
in the observer, so b is exactly the commanded flat acceleration).

Options (``FollowerOptions``)
-----------------------------
- ``m_from = "v_hat"`` (default, choice 2): M is built from v_M = v_hat of eq. (23).
  ``"unclutched"``: v_M = e2_hat + r', the observer's own-velocity estimate without the clutch;
  more robust when a car starts far off its reference and in chains.
- ``use_disturbance = False`` ("z = 0"): the observer is built with no disturbance states at all
  (observer order p = 0: states e1, e2 only; gains from the same ``ObserverDesign`` with
  ``disturbance_order = 0`` and explicit poles dropped, e.g. (s + 20)^2 instead of (s + 20)^5),
  and z1 = 0 in the law (a_vec = -k1 e2s - k0 e). Nothing of a disturbance model is left, so the
  comparison measures what the GPI internal model buys (``agents.linear_model.loop_gains``
  builds the same loop). The telemetry's z1 columns are then 0.

Guards (counted in ``guards``, flagged in the ``ControlOutput``)
-----------------------------------------------------------------
- ``s_min``: when |v_M| < s_min, M is built from v_M scaled up to s_min in its own direction
  (or, if v_M is numerically zero, in the direction used on the previous tick, so a car at
  rest keeps its heading instead of the arbitrary +x of ``guard_speed``).
- ``reversal``: flagged when v_M points backwards along the reference velocity (v_M . r' < 0),
  i.e. the speed the law assumes would be a reversal of the car. Counted only, as in the
  leader: the plant's speed floor (``ActuatorLimits.v_min_mps = 0``) is what keeps a car from
  reversing (the "robust options").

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
  and the car keeps its current path (heading and curvature at the entry), dead-reckoned from its
  own commands. Mode 1 (stale, counted in ``stale_ticks``) while ``stale_for_s <=
  stale_timeout_s``: coast, a = 0. Mode 2 (rest) afterwards: decelerate, a = -min(rest_decel, s /
  REST_TAU_S), w = kappa s, with s^2 |kappa| <= ``rest_lat_accel_mps2``. ``rest_entries`` counts
  the entries into mode 2. The speed never rises during the stop and never goes below 0. (Chasing
  the held point instead, as the first version did, reverses the car at the paper's speed.) The
  observer keeps running (b = the flat acceleration of the command); it is re-initialised at the
  resume.
- Resume (stopped and the reference fresh again): a catch-up (``agents.outage.CatchUp``) shifts
  the reference by an offset D(t) that puts it exactly on the car (position, dead-reckoned
  velocity) and decays to 0 as a quintic whose acceleration is at most
  ``catchup_accel_mps2``. The observer is re-initialised at zero error on the shifted
  reference (e2 = 0, z = 0), the clutch restarts from 0 (the disturbance estimate z starts at
  0), ``resumes`` is counted and the tick runs in mode 0 on r + D. The reported ``ref_p`` /
  ``ref_dp`` are those of the shifted reference while the catch-up lasts.

:meth:`start` needs a valid reference (at least one sample in the history).

Per-tick ordering: the same as ``agents/leader.py`` (its module docstring): at tick k the
observer is first advanced over the actual elapsed time t_k - t_{k-1} with (e_{k-1}, b_{k-1})
held, then u_k is computed from xi_k and the current e_k, applied at t_k and held.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from agents.clutch import clutch
from agents.config import CarConfig
from agents.control_output import (
    MODE_REST,
    MODE_STALE,
    MODE_TRACK,
    ControlOutput,
    GuardCounters,
    elapsed_s,
    step_input,
)
from agents.delayed_reference import DelayedReference
from agents.flatness import guard_speed_xy, u_from_flat
from agents.gains import controller_gains, observer_gains
from agents.observer import GPIObserver
from agents.outage import REST_TAU_S, CatchUp, SafeStop

__all__ = ["REST_TAU_S", "FollowerController"]
_TINY_SPEED = 1e-12  # m/s: below this a velocity has no usable direction
LATE_MEMORY_S = 5.0  # how long a recovered staleness counts as the link's lateness, s


class FollowerController:
    """Eq. (22)-(25), (28), (29): the follower's controller (pure: no clock, no I/O).

    Parameters
    ----------
    cfg : CarConfig
        role "follower"; uses ``observer``, ``controller``, ``clutch_eps_s``, ``s_min_mps``,
        ``follower`` (options) and ``reconstruction.stale_timeout_s``.

    Attributes
    ----------
    guards : GuardCounters
    observer : GPIObserver
        Order n + p = 5 by default; 2 with ``use_disturbance = False``.
    k0, k1 : float
    mode : int
        Mode of the last tick (0 track, 1 stale, 2 rest).
    """

    def __init__(self, cfg: CarConfig) -> None:
        if cfg.role != "follower":
            raise ValueError(f"FollowerController needs role 'follower', got {cfg.role!r}")
        opts = cfg.follower  # options and ranges: checked by agents.config when cfg was built
        self.cfg = cfg
        self.k0, self.k1 = controller_gains(cfg.controller)
        self._use_z = bool(opts.use_disturbance)
        design = cfg.observer
        if not self._use_z:
            design = replace(design, disturbance_order=0, poles=None)
        self.observer = GPIObserver(observer_gains(design, n=2), n=2, axes=2)
        # disturbance_order = 0 is the z = 0 loop too (no z1 state to use)
        self._use_z = self._use_z and self.observer.p >= 1
        self.guards = GuardCounters()
        self.mode = MODE_TRACK
        self._unclutched = opts.m_from == "unclutched"
        if opts.feedforward not in ("none", "reference_acceleration"):
            raise ValueError(f"unknown follower feedforward option {opts.feedforward!r}")
        self._ff = opts.feedforward == "reference_acceleration"
        self._eps = float(cfg.clutch_eps_s)
        self._s_min = float(cfg.s_min_mps)
        self._timeout = float(cfg.reconstruction.stale_timeout_s)
        self._stop = SafeStop(opts.rest_decel_mps2, opts.rest_lat_accel_mps2)
        self._catchup_accel = float(opts.catchup_accel_mps2)
        self._catchup_speed = float(opts.catchup_speed_mps)
        self._catchup: CatchUp | None = None
        self._v_own = (0.0, 0.0)  # the law's own-velocity estimate e2_hat + r' (last tick), m/s
        self._s_fresh = math.inf  # |v_own| at the last fresh tick: the stop's speed cap, m/s
        self._horizon = float(cfg.reconstruction.max_extrapolation_s)
        self._newest: float | None = None  # newest sample time while stale, s (source clock)
        self._t_advanced = 0.0  # tick time at which it last advanced, s
        self._tc: float | None = None  # clutch origin (start or last resume), s
        self._t_prev: float | None = None
        self._y_prev = np.zeros(2)
        self._b_prev = np.zeros(2)
        self._dir = (1.0, 0.0)  # unit direction of the last M (heading estimate)
        self._zero2 = np.zeros(2)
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

    @property
    def started(self) -> bool:
        """True after :meth:`start`."""
        return self._tc is not None

    def start(self, t_s: float, y_meas: np.ndarray, ref: DelayedReference) -> None:
        """Engage at t_s: observer at the measured error, zero velocity error, z = 0 (choice 3).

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
        self.observer.reset(y - ref.p, 0.0)
        self._set_dir(float(ref.dp[0]), float(ref.dp[1]))
        self._tc = float(t_s)
        self._t_prev = None
        self.mode = MODE_TRACK

    def start_at_rest(self, t_s: float, heading_rad: float) -> None:
        """Engage a restarted car standing still (``agents.car.Car.restart_at``): the safe stop
        at speed 0 with the given heading; the first fresh reference resumes it through the
        catch-up from rest (``_resume``), as after a long outage."""
        if not (math.isfinite(t_s) and math.isfinite(heading_rad)):
            raise ValueError("FollowerController.start_at_rest: t_s and heading must be finite")
        self.observer.reset(np.zeros(2), np.zeros(2))
        self._stop.enter(0.0, heading_rad)
        self._dir = (math.cos(heading_rad), math.sin(heading_rad))
        self._tc = float(t_s)
        self._t_prev = None
        self.mode = MODE_REST

    def resync(self, t_s: float, y_meas: np.ndarray, velocity: np.ndarray,
               ref: DelayedReference) -> None:
        """Re-engage after the car's computer was frozen (``agents.car.Car.tick``): its
        estimates are stale, the car kept driving under the held input. The observer does not
        integrate over the gap; the car's velocity (m/s, shape (2,), its odometry) replaces the
        law's own estimate. Stopping: the stop goes on from that speed. Tracking a fresh
        reference: the catch-up from the car's state onto it (as :meth:`_resume`, with
        D'(t0) = velocity - r'(t0)). Otherwise the next :meth:`step` applies the stale policy."""
        y = np.asarray(y_meas, dtype=np.float64)
        vx, vy = (float(c) for c in np.asarray(velocity, dtype=np.float64))
        if y.shape != (2,) or not all(map(math.isfinite, (vx, vy, *y.tolist()))):
            raise ValueError("FollowerController.resync: y_meas and velocity must be finite")
        self._t_prev = None
        self._v_own = (vx, vy)
        self._set_dir(vx, vy)
        s = math.hypot(vx, vy)
        if self._stop.active:
            self._stop.enter(s, math.atan2(self._dir[1], self._dir[0]))
        elif ref.valid and not ref.stale and not self._lost and ref.extrapolated_s == 0.0:
            self._catchup = CatchUp.plan(t_s, y - ref.p, np.array((vx, vy)) - ref.dp,
                                         self._catchup_accel, speed_max_mps=self._catchup_speed)
            self.observer.reset(np.zeros(2), np.zeros(2))  # e = y - (r + D) = 0, e2 = 0, z = 0
            self._tc = float(t_s)
            self.mode = MODE_TRACK

    def _set_dir(self, vx: float, vy: float) -> None:
        s = math.hypot(vx, vy)
        if s > _TINY_SPEED and math.isfinite(s):
            self._dir = (vx / s, vy / s)

    def step(
        self, t_s: float, dt_s: float, y_meas: np.ndarray, ref: DelayedReference,
        ref_accel: tuple[float, float] | None = None,
    ) -> ControlOutput:
        """One control tick (ordering as in ``agents/leader.py``).

        Parameters
        ----------
        t_s : float
            Tick time t_k, s (strictly increasing).
        dt_s : float
            Planned hold of u_k, s (> 0); the observer uses the actual t_{k+1} - t_k.
        y_meas : np.ndarray, shape (2,)
            Own measured position at t_k, m.
        ref : DelayedReference
            ``ReferenceHistory.evaluate(t_k - T)``.
        ref_accel : (float, float) or None
            p''_{k-1}(t_k - T), m/s^2, for the ``feedforward = "reference_acceleration"``
            option (``ReferenceHistory.acceleration_at``); None or an option "none": no
            feed-forward. Used in mode track only.

        Returns
        -------
        ControlOutput
            u_k = (a m/s^2, w rad/s), the estimates xi_k used for it, the mode and guard flags.
        """
        y = step_input("FollowerController", self._tc is not None, dt_s, y_meas)
        obs = self.observer
        # 1. Advance the observer over the interval that just ended (actual elapsed time).
        if self._t_prev is not None:
            elapsed = elapsed_s("FollowerController", self._t_prev, t_s)
            obs.step(elapsed, self._y_prev, self._b_prev)
        self._t_prev = float(t_s)
        # 2. Mode (policy: module docstring and agents/outage.py).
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
                return self._stop_tick(y, ref, dt_s)
            self._resume(t_s, y, ref)
        elif not fresh and (self._lost or not ref.valid or ref.stale_for_s > self._timeout or (
                held and t_s - self._t_advanced > 0.5 * self._horizon)):
            vx, vy = self._v_own  # the car's own velocity: its speed and heading
            s0 = math.hypot(vx, vy)
            th = math.atan2(vy, vx) if s0 > _TINY_SPEED else math.atan2(self._dir[1], self._dir[0])
            self._stop.enter(s0, th, self._s_fresh)
            return self._stop_tick(y, ref, dt_s)
        self.mode = MODE_TRACK if fresh else MODE_STALE
        if not fresh:
            g.stale_ticks += 1
        cu = self._catchup
        if cu is not None:
            if cu.done(t_s):
                self._catchup = None
            else:
                ref = self._shifted(t_s, ref, cu)
        rdx, rdy = (0.0, 0.0) if held else ref.dp.tolist()
        xi = obs.xi
        # 3. Law, eq. (22), (23).
        c = clutch(t_s - self._tc, self._eps)  # type: ignore[operator]  # started: step_input
        xl = xi.tolist()
        e2x, e2y = xl[1]
        z1x, z1y = xl[2] if self._use_z else (0.0, 0.0)
        yx, yy = y.tolist()
        rpx, rpy = ref.p.tolist()
        ex = yx - rpx
        ey = yy - rpy
        if self._unclutched:
            vx, vy = e2x + rdx, e2y + rdy
        else:
            vx, vy = c * e2x + rdx, c * e2y + rdy
        ax = -c * z1x - self.k1 * c * e2x - self.k0 * ex
        ay = -c * z1y - self.k1 * c * e2y - self.k0 * ey
        fx = fy = 0.0
        if self._ff and ref_accel is not None and self.mode == MODE_TRACK:
            fx, fy = ref_accel
            if not (math.isfinite(fx) and math.isfinite(fy)):
                fx = fy = 0.0
        # Guards.
        s = math.hypot(vx, vy)
        if not math.isfinite(s):
            raise ValueError(f"FollowerController.step: non-finite velocity estimate {[vx, vy]}")
        s_acted = s < self._s_min
        if s_acted:  # the guard, with the last heading for a velocity of no direction
            vx, vy = guard_speed_xy(vx, vy, s, self._s_min, self._dir, _TINY_SPEED)
            s = self._s_min
            g.s_min += 1
        rdpx, rdpy = ref.dp.tolist()
        reversal = (vx * rdpx + vy * rdpy) < 0.0
        if reversal:
            g.reversal += 1
        self._dir = (vx / s, vy / s)
        # u = M_inv(v_g) (a_vec + a_ff), eq. (18), (19); the observer's b is the feedback part
        # a_vec only (its disturbance is then the residual a_ff - r'', not -r'').
        tx = ax + fx
        ty = ay + fy
        u = u_from_flat(vx, vy, s, tx, ty)
        w = float(u[1])
        if (not fresh and math.isfinite(self._s_fresh) and u[0] > 0.0
                and ref.stale_for_s
                > self._late_allow * math.exp(-(t_s - self._t_late) / LATE_MEMORY_S)):
            # Outage, before the stop: never speed up on the extrapolated reference (the
            # quadratic extrapolation of a circle would, by 0.15 %): a <= 0, so the true speed
            # never exceeds its value when the loss was noticed; b is the flat acceleration
            # applied. Staleness no longer than the link has shown and recovered from before
            # (_late_allow: late samples, not a fault) still runs the law unclipped.
            u[0] = 0.0
            dx, dy = vx / s, vy / s
            ax, ay = -s * w * dy, s * w * dx
        if not held:  # held, the observer's e2 is relative to a point that just stopped moving
            self._v_own = (e2x + rdpx, e2y + rdpy)  # own velocity: the reference's true rate
            self._stop.observe_command(s, w, dt_s)
        if fresh:
            self._s_fresh = math.hypot(*self._v_own)
        self._y_prev[0] = ex
        self._y_prev[1] = ey
        self._b_prev[0] = ax
        self._b_prev[1] = ay
        return ControlOutput(
            u=u, e_hat=xi[0], e2_hat=xi[1], z1=xi[2] if self._use_z else self._zero2.copy(),
            ref_p=ref.p, ref_dp=ref.dp, c=c, mode=self.mode, guard_s_min=s_acted,
            guard_reversal=reversal,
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
        """Fresh again after a stop: plan the catch-up, re-initialise the observer on it."""
        vx, vy = self._stop.velocity()
        self._stop.leave()
        d0 = y - ref.p
        dd0 = np.array((vx, vy)) - ref.dp
        self._catchup = CatchUp.plan(t_s, d0, dd0, self._catchup_accel,
                                     speed_max_mps=self._catchup_speed)
        self.observer.reset(np.zeros(2), np.zeros(2))  # e = y - (r + D) = 0, e2 = 0, z = 0
        self._tc = float(t_s)
        self.guards.resumes += 1
        self.mode = MODE_TRACK

    def _stop_tick(self, y: np.ndarray, ref: DelayedReference, dt_s: float) -> ControlOutput:
        """One tick of the safe stop: coast (mode 1) until the timeout, then rest (mode 2)."""
        stop = self._stop
        resting = self._lost or (not ref.valid) or ref.stale_for_s > self._timeout
        if resting and self.mode != MODE_REST:
            self.guards.rest_entries += 1
        self.mode = MODE_REST if resting else MODE_STALE
        if not resting:
            self.guards.stale_ticks += 1
        self._catchup = None
        xi = self.observer.xi
        th = stop.heading_rad
        vx, vy = xi[1].tolist()
        if ref.valid and ref.stale_for_s <= ref.extrapolated_s:  # reference still moving
            vx, vy = vx + float(ref.dp[0]), vy + float(ref.dp[1])
        a, w = stop.command(resting, dt_s, vx * math.cos(th) + vy * math.sin(th))
        th = stop.heading_rad
        s = stop.speed_mps
        dx, dy = math.cos(th), math.sin(th)
        # The observer keeps running on e = y - r with b = the flat acceleration of (a, w).
        self._y_prev[0] = float(y[0]) - float(ref.p[0])
        self._y_prev[1] = float(y[1]) - float(ref.p[1])
        self._b_prev[0] = a * dx - s * w * dy
        self._b_prev[1] = a * dy + s * w * dx
        if s > _TINY_SPEED:
            self._dir = (dx, dy)
        z1 = xi[2] if self._use_z else self._zero2
        return ControlOutput(
            u=np.array([a, w]), e_hat=xi[0], e2_hat=xi[1], z1=np.array(z1), ref_p=ref.p,
            ref_dp=ref.dp, c=0.0, mode=self.mode,
        )
