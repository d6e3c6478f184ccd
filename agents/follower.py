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

Stale / rest / resume policy (``ReconstructionOptions``, ``FollowerOptions.rest_decel_mps2``)
-------------------------------------------------------------------------------------------
The mode is decided at the start of each tick from the ``DelayedReference`` of this tick.

- Mode 0, track: the reference is fresh (a sample at or after t - T exists).
- Mode 1, stale (``ref.stale`` and ``ref.stale_for_s <= stale_timeout_s``): keep the law running
  on the reference the history gives: extrapolated up to ``max_extrapolation_s`` past the newest
  sample, then held. Counted per tick in ``stale_ticks``. The reference's rate used in
  v_hat is ``ref.dp`` while extrapolating and 0 once the position is held
  (``stale_for_s > extrapolated_s``): held, the reference point does not move, so the car's
  velocity is e2_hat + 0 (the history keeps ``dp`` only to give a direction).
- Mode 2, rest (stale for longer than ``stale_timeout_s``, or no sample at all): the law is
  disengaged and the car is brought smoothly to rest along its current heading:
  a = -min(rest_decel, s_est / REST_TAU_S), w = 0. s_est starts at the entry as
  max(0, v_own . d), the observer's own-speed estimate (v_own = e2_hat + reference rate)
  projected on the direction d of M, and is then dead-reckoned with the commanded a held over
  each tick (s_est += a dt, floored at 0): the plant's speed obeys v' = a exactly, so this does
  not depend on an observer whose reference has stopped. The observer keeps running
  (b = a d, the flat acceleration of that command). ``rest_entries`` counts the entries. The
  car stops within about v / rest_decel + a few REST_TAU_S (an error in the entry estimate
  leaves that much speed, or reverses by it without a speed floor).
- Resume (in rest and the reference fresh again): the observer is re-initialised at the measured
  error e with e2 = s_est d - r' (s_est the dead-reckoned speed, so e2_hat + r' equals the
  car's own velocity estimate; z = 0), the clutch restarts from 0 at this tick, ``resumes``
  is counted and the tick runs in mode 0.
  From stale (mode 1) a fresh reference simply returns to mode 0 (not counted as a resume: the
  law never stopped).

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
)
from agents.delayed_reference import DelayedReference
from agents.gains import controller_gains, observer_gains
from agents.observer import GPIObserver

REST_TAU_S = 0.5  # time constant of the final approach to rest, s
_TINY_SPEED = 1e-12  # m/s: below this a velocity has no usable direction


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
        opts = cfg.follower
        if opts.m_from not in ("v_hat", "unclutched"):
            raise ValueError(f"unknown follower m_from option {opts.m_from!r}")
        if not (cfg.clutch_eps_s > 0.0 and math.isfinite(cfg.clutch_eps_s)):
            raise ValueError(f"clutch_eps_s must be > 0, got {cfg.clutch_eps_s!r}")
        if not (cfg.s_min_mps > 0.0 and math.isfinite(cfg.s_min_mps)):
            raise ValueError(f"s_min_mps must be > 0, got {cfg.s_min_mps!r}")
        if not (opts.rest_decel_mps2 > 0.0 and math.isfinite(opts.rest_decel_mps2)):
            raise ValueError(f"rest_decel_mps2 must be > 0, got {opts.rest_decel_mps2!r}")
        timeout = cfg.reconstruction.stale_timeout_s
        if not (timeout >= 0.0 and math.isfinite(timeout)):
            raise ValueError(f"stale_timeout_s must be finite and >= 0, got {timeout!r}")
        if not (cfg.delay_s >= 0.0 and math.isfinite(cfg.delay_s)):
            raise ValueError(f"delay_s must be finite and >= 0, got {cfg.delay_s!r}")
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
        self._timeout = float(timeout)
        self._rest_decel = float(opts.rest_decel_mps2)
        self._tc: float | None = None  # clutch origin (start or last resume), s
        self._t_prev: float | None = None
        self._y_prev = np.zeros(2)
        self._b_prev = np.zeros(2)
        self._dir = (1.0, 0.0)  # unit direction of the last M (heading estimate)
        self._zero2 = np.zeros(2)
        self._s_rest = 0.0  # dead-reckoned speed in the rest mode, m/s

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
        if self._tc is None:
            raise ValueError("FollowerController.step called before start")
        if not (dt_s > 0.0):
            raise ValueError(f"FollowerController.step: dt_s must be > 0, got {dt_s!r}")
        y = y_meas if type(y_meas) is np.ndarray else np.asarray(y_meas, dtype=np.float64)
        if y.shape != (2,):
            raise ValueError("FollowerController.step: y_meas must have shape (2,)")
        obs = self.observer
        # 1. Advance the observer over the interval that just ended (actual elapsed time).
        if self._t_prev is not None:
            elapsed = t_s - self._t_prev
            if not elapsed > 0.0:
                raise ValueError(
                    f"FollowerController.step: time went from {self._t_prev} to {t_s}"
                )
            obs.step(elapsed, self._y_prev, self._b_prev)
        self._t_prev = float(t_s)
        # 2. Mode.
        g = self.guards
        held = ref.stale and ref.stale_for_s > ref.extrapolated_s
        rdx, rdy = (0.0, 0.0) if held else ref.dp.tolist()
        timed_out = (not ref.valid) or (ref.stale and ref.stale_for_s > self._timeout)
        xi = obs.xi
        if self.mode == MODE_REST:
            if ref.valid and not ref.stale:
                self._resume(t_s, y, ref, xi)
                xi = obs.xi
            else:
                return self._rest_tick(y, ref, xi, rdx, rdy, dt_s, False)
        elif timed_out:
            g.rest_entries += 1
            self.mode = MODE_REST
            return self._rest_tick(y, ref, xi, rdx, rdy, dt_s, True)
        elif ref.stale:
            self.mode = MODE_STALE
        else:
            self.mode = MODE_TRACK
        if self.mode == MODE_STALE:
            g.stale_ticks += 1
        # 3. Law, eq. (22), (23).
        c = clutch(t_s - self._tc, self._eps)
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
        if s_acted:
            if s > _TINY_SPEED:
                k = self._s_min / s
                vx, vy = vx * k, vy * k
            else:
                vx, vy = self._dir[0] * self._s_min, self._dir[1] * self._s_min
            s = self._s_min
            g.s_min += 1
        rdpx, rdpy = ref.dp.tolist()
        reversal = (vx * rdpx + vy * rdpy) < 0.0
        if reversal:
            g.reversal += 1
        self._dir = (vx / s, vy / s)
        # u = M_inv(v_g) (a_vec + a_ff), written out; the observer's b is the feedback part
        # a_vec only (its disturbance is then the residual a_ff - r'', not -r'').
        tx = ax + fx
        ty = ay + fy
        u = np.array([(vx * tx + vy * ty) / s, (vx * ty - vy * tx) / (s * s)])
        self._y_prev[0] = ex
        self._y_prev[1] = ey
        self._b_prev[0] = ax
        self._b_prev[1] = ay
        return ControlOutput(
            u=u, e_hat=xi[0], e2_hat=xi[1], z1=xi[2] if self._use_z else self._zero2.copy(),
            ref_p=ref.p, ref_dp=ref.dp, c=c, mode=self.mode, guard_s_min=s_acted,
            guard_reversal=reversal,
        )

    def _resume(self, t_s: float, y: np.ndarray, ref: DelayedReference, xi: np.ndarray) -> None:
        s_est = self._s_rest
        v_own = np.array([s_est * self._dir[0], s_est * self._dir[1]])
        self.observer.reset(y - ref.p, v_own - ref.dp)
        self._tc = float(t_s)
        self.guards.resumes += 1
        self.mode = MODE_TRACK

    def _own_speed(self, xi: np.ndarray, rdx: float, rdy: float) -> float:
        vx = float(xi[1][0]) + rdx
        vy = float(xi[1][1]) + rdy
        return max(0.0, vx * self._dir[0] + vy * self._dir[1])

    def _rest_tick(
        self, y: np.ndarray, ref: DelayedReference, xi: np.ndarray, rdx: float, rdy: float,
        dt_s: float, entering: bool,
    ) -> ControlOutput:
        if entering:
            self._s_rest = self._own_speed(xi, rdx, rdy)
        a = -min(self._rest_decel, self._s_rest / REST_TAU_S)
        self._s_rest = max(0.0, self._s_rest + a * dt_s)  # dead reckoning of the held a
        dx, dy = self._dir
        # The observer keeps running on e = y - r with b = the flat acceleration a d.
        self._y_prev[0] = float(y[0]) - float(ref.p[0])
        self._y_prev[1] = float(y[1]) - float(ref.p[1])
        self._b_prev[0] = a * dx
        self._b_prev[1] = a * dy
        z1 = xi[2] if self._use_z else self._zero2
        return ControlOutput(
            u=np.array([a, 0.0]), e_hat=xi[0], e2_hat=xi[1], z1=np.array(z1), ref_p=ref.p,
            ref_dp=ref.dp, c=0.0, mode=MODE_REST,
        )
