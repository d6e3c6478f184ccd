"""Eq. (13)-(15): the leader's GPI controller tracking a reference p*(t).

Per axis, with the clutch c = clutch(t - t0, eps) (eq. 28):

    v_sm  = c (v_hat - p*') + p*'              choice 1, ``clutch="velocity_error"`` (default)
    v_sm  = c v_hat                            ``clutch="literal"``
    a_vec = p*'' - k1 (v_sm - p*') - k0 (y - p*)  [- c z1 with ``cancel_disturbance``]
    u     = (a, w) = M_inv(v_g) a_vec,   v_g = guard_speed(v_M, s_min) (agents.flatness)

v_M is the velocity M is built from (``m_from``):

- ``"v_sm"`` (default, equations.md): v_M = v_sm, the clutched ("smoothed") estimate, in the law
  and in the observer's b = M(v_g) u.
- ``"e2_hat"``: v_M = v_hat, the unsmoothed velocity estimate (x_hat_2L of the paper). This is
  the literal reading of eq. (13), (14): only the k1 term uses the smoothed x_hat_{L,sm}; M, in
  the law and in the observer, uses x_hat_2L. The two differ only during the clutch (t < eps).

Deviation: the default builds M from v_sm (docs/equations.md's [v'; w] = M(v_sm)^-1 a), not from
x_hat_2L as (13)/(14) read. Measured on the paper scenario (1 kHz, tracking-error observer):
max error after the clutch 0.171 m ("v_sm") vs 0.152 m ("e2_hat"), RMS 1.63e-2 vs 1.36e-2 m;
both reach round-off on the circle.

v_hat is the observer's velocity estimate. Two observers (``observer_on``):

- ``"tracking_error"`` (default): the GPI observer runs on e = y - p* with input term
  b = a_vec - p*'' (e'' = p'' - p*''); v_hat = e2_hat + p*'. It is the same continuous-time law
  with a better digital realisation: on a reference the car can follow exactly the held terms are
  zero and the steady error is at round-off.
- ``"position"``: the paper's observer on the raw position with b = M(v_g) u = a_vec;
  v_hat = e2_hat. Holding the feedforward over a tick leaves a steady error of about a mm at 1 kHz.

Both start (choice 3) with e1 = the measured value, a zero velocity-*error* estimate
(``e2 = 0`` on the tracking error, ``e2 = p*'(t0)`` on the position) and z = 0.

Guards: ``s_min`` when |v_M| < s_min (M is built from the raised v_g); ``reversal`` when v_M
points backwards along the reference (v_M . p*' < 0), i.e. the speed the law assumes would be a
reversal of the car; it is counted and flagged only (the plant's speed floor, ActuatorLimits
``v_min_mps``, is what keeps the car from reversing).

Restart (``start_at_rest``, a ``[[faults]] kind = "restart"`` of the leader): the new computer
finds the car standing still where the old one died, and p*(t) has moved on. The law tracks
r_c = p* + D, the catch-up offset of ``agents/outage.py`` (the follower's, with the same bound
``follower.catchup_accel_mps2``), started with D''(t0) so that r_c leaves forward along the
car's heading; feed-forward p*'' + D''. The telemetry's reference columns stay p*(t); the
divergence check adds ``catchup_offset``.

Per-tick ordering (the follower uses the same one; a sampled-data model must reproduce it)
-----------------------------------------------------------------------------------------
At tick k, time t_k, with measurement y_k (of the position at t_k):

1. If a previous tick exists, advance the observer over the actual elapsed time
   dt = t_k - t_{k-1} with (y_{k-1}, b_{k-1}) held (exact ZOH). This is the same as advancing at
   the end of tick k-1 over that tick's actual length; doing it now means a late tick uses its
   true elapsed time, which only becomes known at t_k. The ``dt_s`` argument of :meth:`step`
   (the planned hold) is not used by the observer.
2. Evaluate p*(t_k), c(t_k - t0). Read e1, e2, z1 = xi_k: estimates built from y_0..y_{k-1}
   (y_k has not entered the observer yet).
3. Compute u_k from xi_k and the *current* measurement y_k (the proportional term -k0 (y_k - p*)).
4. Return u_k; the caller applies it at t_k and holds it over [t_k, t_{k+1}] (no one-tick delay).
5. Store (y_k, b_k) (b_k from u_k as above) for step 1 of tick k+1.

In discrete form: xi_{k+1} = Ad(t_{k+1} - t_k) xi_k + Bd b_k + Ld y_k, u_k = f(xi_k, y_k, t_k).
The returned ``ControlOutput`` carries xi_k (the estimates used for u_k).
"""

from __future__ import annotations

import math

import numpy as np

from agents.clutch import clutch
from agents.config import CarConfig
from agents.control_output import (
    MODE_TRACK,
    ControlOutput,
    GuardCounters,
    elapsed_s,
    step_input,
)
from agents.flatness import guard_speed_xy, u_from_flat
from agents.gains import controller_gains, observer_gains
from agents.observer import GPIObserver
from agents.outage import CatchUp, start_accel
from agents.references import Reference


class LeaderController:
    """Eq. (13)-(15): the leader's controller (pure: no clock, no I/O).

    Parameters
    ----------
    cfg : CarConfig
        role "leader"; uses ``observer``, ``controller``, ``clutch_eps_s``, ``s_min_mps``,
        ``leader`` (options).
    reference : Reference
        p*(t), evaluated at the run time t_s passed to :meth:`step`.

    Attributes
    ----------
    guards : GuardCounters
    observer : GPIObserver
    k0, k1 : float
    """

    def __init__(self, cfg: CarConfig, reference: Reference) -> None:
        if cfg.role != "leader":
            raise ValueError(f"LeaderController needs role 'leader', got {cfg.role!r}")
        opts = cfg.leader  # options and ranges: checked by agents.config when cfg was built
        self.cfg = cfg
        self.reference = reference
        self.k0, self.k1 = controller_gains(cfg.controller)
        self.observer = GPIObserver(observer_gains(cfg.observer, n=2), n=2, axes=2)
        self.guards = GuardCounters()
        self._on_error = opts.observer_on == "tracking_error"
        self._literal = opts.clutch == "literal"
        self._cancel = bool(opts.cancel_disturbance)
        self._m_from_v_hat = opts.m_from == "e2_hat"
        self._eps = float(cfg.clutch_eps_s)
        self._s_min = float(cfg.s_min_mps)
        self._t0: float | None = None
        self._t_prev: float | None = None
        self._y_prev = np.zeros(2)
        self._b_prev = np.zeros(2)
        # Restart (start_at_rest): the catch-up onto p* with the follower's bound (one option)
        self._catchup_accel = float(cfg.follower.catchup_accel_mps2)
        self._catchup_speed = float(cfg.follower.catchup_speed_mps)
        self._catchup: CatchUp | None = None
        self.catchup_offset = (0.0, 0.0)  # (Dx, Dy) the law added to p* at the last tick, m
        self._fallback = (1.0, 0.0)  # direction of a v_M of exactly zero (guard_speed_xy)

    @property
    def started(self) -> bool:
        """True after :meth:`start`."""
        return self._t0 is not None

    def start(self, t_s: float, y_meas: np.ndarray) -> None:
        """Engage at t0 = t_s: reset the observer from the measurement (choice 3).

        Parameters
        ----------
        t_s : float
            Engagement time t0, s (the clutch runs from here).
        y_meas : np.ndarray, shape (2,)
            Measured position at t0, m.
        """
        y = np.asarray(y_meas, dtype=np.float64)
        if y.shape != (2,) or not np.all(np.isfinite(y)):
            raise ValueError("LeaderController.start: y_meas must be finite, shape (2,)")
        if not math.isfinite(t_s):
            raise ValueError(f"LeaderController.start: t_s must be finite, got {t_s!r}")
        ref = self.reference.evaluate(t_s)
        if self._on_error:
            self.observer.reset(y - ref.p, 0.0)
        else:
            self.observer.reset(y, ref.dp)
        self._t0 = float(t_s)
        self._t_prev = None

    def resync(self, t_s: float, y_meas: np.ndarray, velocity: np.ndarray,
               heading_rad: float) -> None:
        """Re-engage after the car's computer was frozen (``agents.car.Car.tick``): the car kept
        driving under the held input, so its estimates are stale and it may be far from p*.
        As :meth:`start_at_rest`, but from the car's velocity (m/s, shape (2,), its odometry):
        the law tracks r_c = p* + D with D(t0) = y - p*(t0), D'(t0) = velocity - p*'(t0),
        D''(t0) = 0, within the catch-up bounds; the observer restarts at zero error on r_c
        and the clutch at t0."""
        y = np.asarray(y_meas, dtype=np.float64)
        v = np.asarray(velocity, dtype=np.float64)
        if y.shape != (2,) or v.shape != (2,) or not (np.all(np.isfinite(y))
                                                      and np.all(np.isfinite(v))):
            raise ValueError("LeaderController.resync: y_meas and velocity must be finite (2,)")
        ref = self.reference.evaluate(t_s)
        self._catchup = CatchUp.plan(t_s, y - ref.p, v - np.asarray(ref.dp), self._catchup_accel,
                                     speed_max_mps=self._catchup_speed)
        if self._on_error:
            self.observer.reset(np.zeros(2), 0.0)
        else:
            self.observer.reset(y, v)
        self._fallback = (math.cos(heading_rad), math.sin(heading_rad))
        self._t0 = float(t_s)
        self._t_prev = None

    def start_at_rest(self, t_s: float, y_meas: np.ndarray, heading_rad: float) -> None:
        """Engage a restarted leader standing still at y_meas (m) with heading_rad (rad) at
        t0 = t_s: its reference p* has moved on while its computer was down. The law tracks
        r_c = p* + D, the catch-up of ``agents.outage.CatchUp`` with D(t0) = y - p*(t0),
        D'(t0) = -p*'(t0) (the car is at rest), D''(t0) such that r_c''(t0) points forward
        along the heading (``agents.outage.start_accel``: a car at rest can only leave that
        way), |D''| <= ``follower.catchup_accel_mps2`` and |D'| <= ``follower.catchup_speed_mps``
        (the same bounds as a follower's catch-up); feed-forward p*'' + D''. The observer starts
        at zero error on r_c (e1 = 0, e2 = 0, z = 0; on the position: y, 0), the clutch at t0;
        a velocity of exactly zero builds M along the heading. After the catch-up, r_c = p*.
        """
        y = np.asarray(y_meas, dtype=np.float64)
        if y.shape != (2,) or not np.all(np.isfinite(y)):
            raise ValueError("LeaderController.start_at_rest: y_meas must be finite, shape (2,)")
        if not (math.isfinite(t_s) and math.isfinite(heading_rad)):
            raise ValueError("LeaderController.start_at_rest: t_s and heading must be finite")
        ref = self.reference.evaluate(t_s)
        self._catchup = CatchUp.plan(t_s, y - ref.p, -np.asarray(ref.dp), self._catchup_accel,
                                     start_accel(heading_rad, ref.ddp, self._catchup_accel),
                                     speed_max_mps=self._catchup_speed)
        if self._on_error:
            self.observer.reset(np.zeros(2), 0.0)
        else:
            self.observer.reset(y, 0.0)
        self._fallback = (math.cos(heading_rad), math.sin(heading_rad))
        self._t0 = float(t_s)
        self._t_prev = None

    @property
    def catchup(self) -> CatchUp | None:
        """The restart's catch-up while it lasts (None otherwise)."""
        return self._catchup

    def step(self, t_s: float, dt_s: float, y_meas: np.ndarray) -> ControlOutput:
        """One control tick (see the module docstring for the ordering).

        Parameters
        ----------
        t_s : float
            Tick time t_k, s (strictly increasing).
        dt_s : float
            Planned hold of u_k, s (> 0); the observer uses the actual t_{k+1} - t_k instead.
        y_meas : np.ndarray, shape (2,)
            Measured position at t_k, m.

        Returns
        -------
        ControlOutput
            u_k = (a m/s^2, w rad/s) and the estimates xi_k used for it.
        """
        y = step_input("LeaderController", self._t0 is not None, dt_s, y_meas)
        obs = self.observer
        # 1. Advance the observer over the interval that just ended (actual elapsed time).
        if self._t_prev is not None:
            obs.step(elapsed_s("LeaderController", self._t_prev, t_s), self._y_prev, self._b_prev)
        # 2. Reference, clutch, estimates xi_k.
        ref = self.reference.evaluate(t_s)
        c = clutch(t_s - self._t0, self._eps)  # type: ignore[operator]  # started: step_input
        e1, e2, z1 = obs.estimates()
        # Scalar arithmetic per axis (cheaper than numpy on shape-(2,) arrays).
        px, py = float(ref.p[0]), float(ref.p[1])
        dpx, dpy = float(ref.dp[0]), float(ref.dp[1])
        ddpx, ddpy = float(ref.ddp[0]), float(ref.ddp[1])
        cu = self._catchup
        if cu is not None:  # a restart's catch-up: track r_c = p* + D (start_at_rest)
            if cu.done(t_s):
                self._catchup, self.catchup_offset = None, (0.0, 0.0)
            else:
                dx, dy, ddx, ddy = cu.offset(t_s)
                fx, fy = cu.accel(t_s)
                px, py, dpx, dpy = px + dx, py + dy, dpx + ddx, dpy + ddy
                ddpx, ddpy = ddpx + fx, ddpy + fy
                self.catchup_offset = (dx, dy)
        yx, yy = float(y[0]), float(y[1])
        e2x, e2y = float(e2[0]), float(e2[1])
        if self._on_error:  # v_hat = e2_hat + p*'
            vhx, vhy = e2x + dpx, e2y + dpy
        else:  # v_hat = e2_hat
            vhx, vhy = e2x, e2y
        # 3. Law, eq. (13).
        if self._literal:
            vsx, vsy = c * vhx, c * vhy
        else:
            vsx, vsy = c * (vhx - dpx) + dpx, c * (vhy - dpy) + dpy
        vmx, vmy = (vhx, vhy) if self._m_from_v_hat else (vsx, vsy)  # v_M
        s = math.hypot(vmx, vmy)
        if not (math.isfinite(s) and math.isfinite(vsx) and math.isfinite(vsy)):
            raise ValueError("LeaderController.step: non-finite velocity estimate")
        s_acted = s < self._s_min
        if s_acted:  # guard_speed: raise |v_M| to s_min keeping its direction
            vgx, vgy = guard_speed_xy(vmx, vmy, s, self._s_min, self._fallback)
            s = math.hypot(vgx, vgy)
        else:
            vgx, vgy = vmx, vmy
        reversal = vmx * dpx + vmy * dpy < 0.0
        k0, k1 = self.k0, self.k1
        ax = ddpx - k1 * (vsx - dpx) - k0 * (yx - px)
        ay = ddpy - k1 * (vsy - dpy) - k0 * (yy - py)
        if self._cancel:
            ax -= c * float(z1[0])
            ay -= c * float(z1[1])
        u = u_from_flat(vgx, vgy, s, ax, ay)  # M_inv(v_g) a_vec, eq. (18), (19)
        # 5. Input term for the observer: b = M(v_g) u = a_vec (same M in law and observer).
        yp, bp = self._y_prev, self._b_prev
        if self._on_error:
            bp[0], bp[1] = ax - ddpx, ay - ddpy
            yp[0], yp[1] = yx - px, yy - py
        else:
            bp[0], bp[1] = ax, ay
            yp[0], yp[1] = yx, yy
        self._t_prev = float(t_s)
        if s_acted:
            self.guards.s_min += 1
        if reversal:
            self.guards.reversal += 1
        return ControlOutput(
            u=u, e_hat=e1, e2_hat=e2, z1=z1, ref_p=ref.p, ref_dp=ref.dp, c=c,
            mode=MODE_TRACK, guard_s_min=s_acted, guard_reversal=reversal,
        )
