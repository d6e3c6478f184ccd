"""What a follower does while its predecessor is lost, and how it gets back: safe stop, catch-up.

Pure (numpy and the standard library); no clock, no I/O. ``agents/follower.py`` owns the modes
and calls into this module; this module owns the rules of the outage policy.

Safe stop (``SafeStop``), entered when the reference is no longer usable (held past the
extrapolation horizon, timed out, or no sample at all)
    The car keeps its *current path*: its heading theta and curvature kappa at the entry, and is
    dead-reckoned from its own commands (the plant obeys v' = a, theta' = w exactly)::

        coast  (stale, until stale_for_s > stale_timeout_s):  a = 0
        rest   (afterwards):  a = -min(rest_decel_mps2, s_m / REST_TAU_S)
        w = kappa s,   s' = a (floored at 0),   theta' = w

    with two corrections. (1) While s is above s_cap, the speed estimate at the last fresh tick
    (the speed "before the fault"), a = -min(rest_decel_mps2, (s - s_cap) / dt): the quadratic
    extrapolation of a curved path speeds the car up slightly (0.15 % on the paper's circle),
    and the stop takes that back first. (2) The final approach uses s_m = min(s, max(0, s_obs)),
    where s_obs is the observer's own-speed estimate on the held reference (e2_hat + r' along
    the heading, corrected by the measurements): the dead-reckoned s alone carries the error of
    the entry estimate (measured 2e-4 m/s at the paper's speed, which reversed the car by that
    much), while s_m never exceeds a correct estimate, so the true speed decays to 0 without
    crossing it.

    so the longitudinal acceleration is bounded by ``rest_decel_mps2`` and the lateral one,
    s^2 |kappa|, by ``rest_lat_accel_mps2`` (kappa is clipped at the entry to
    rest_lat_accel_mps2 / s0^2; s only decreases afterwards). The speed never rises above its
    entry value s0 (a <= 0) and never goes below 0 (a only while s > 0): no reversal, provided the
    entry estimate s0 is the car's true speed. s0 = max(0, v_own . d), the observer's own-velocity
    estimate (e2_hat + r') projected on the heading d; kappa = w / s from the law's last commands,
    low-pass filtered with ``CURVATURE_TAU_S``. On the paper's circle the car therefore stays on
    the circle while it coasts and stops.

Catch-up (``CatchUp``), started when the reference is fresh again
    A bounded transient back onto p_{k-1}(t - T): the law tracks the shifted reference
    r_c(t) = r(t) + D(t), where the offset D (per axis) is the quintic that starts at
    D(t0) = y - r(t0), D'(t0) = v_car - r'(t0), D''(t0) = 0 and reaches D = D' = D'' = 0 at
    t0 + duration. At t0 the shifted reference sits exactly on the car (position and velocity),
    so the observer is re-initialised there with zero error (e1 = y - r_c, e2 = 0, z = 0). The
    duration is the shortest that keeps the offset's acceleration |D''| <= catchup_accel_mps2
    and its speed |D'| <= catchup_speed_mps (or |D'(t0)| if larger; see ``catchup_duration``),
    at least ``CATCHUP_MIN_S``; so the car's flat acceleration is r'' + D'' plus small feedback,
    bounded by the predecessor's own acceleration plus ``catchup_accel_mps2``, and its speed by
    the predecessor's plus ``catchup_speed_mps``: an outage of any length gives a longer
    catch-up, not a faster one. After t0 + duration the law tracks r itself.

    The leader uses the same catch-up after a restart (``agents/leader.py``
    ``start_at_rest``): r = p*(t), its own reference, which has moved on while its computer was
    down; the car stands still at t0 (D'(t0) = -p*'(t0)), and the law's feed-forward is
    p*'' + D'' (``CatchUp.accel``). The bound is the same option, ``catchup_accel_mps2``. A car
    at rest can only leave along its heading, so this catch-up also sets D''(t0) (a third basis
    function, ``start_accel``): r_c''(t0) points forward along the heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

REST_TAU_S = 0.5  # time constant of the final approach to rest, s
CURVATURE_TAU_S = 0.05  # low-pass time constant of the curvature estimate kept for a stop, s
CATCHUP_MIN_S = 0.5  # shortest catch-up, s
CATCHUP_MAX_S = 60.0  # longest catch-up, s (reached only for offsets of hundreds of metres)
_GRID = np.linspace(0.0, 1.0, 65)
START_ACCEL_FRAC = 0.25  # a restart from rest: forward acceleration, x the bound (at most), 1
START_BOUND_FRAC = 0.9  # ... with |D''(t0)| within this share of the bound, 1


_Tau = TypeVar("_Tau", float, np.ndarray)  # the quintic basis works on a float or an array


def _quintic_dd(tau: _Tau) -> tuple[_Tau, _Tau, _Tau]:
    """(h0'', h1'', h2'') of the quintic basis (:func:`_quintic`) at tau (derivatives in tau)."""
    return (-60.0 * tau + 180.0 * tau**2 - 120.0 * tau**3,
            -36.0 * tau + 96.0 * tau**2 - 60.0 * tau**3,
            1.0 - 9.0 * tau + 18.0 * tau**2 - 10.0 * tau**3)


# Quintic Hermite basis on tau in [0, 1] with end values 0: second derivatives of
# h0 (value 1 at 0), h1 (slope 1 at 0) and h2 (second derivative 1 at 0), per unit duration.
_H0_DD, _H1_DD, _H2_DD = _quintic_dd(_GRID)


def _quintic(tau: float) -> tuple[float, float, float, float, float, float]:
    """(h0, h0', h1, h1', h2, h2') of the quintic basis at tau in [0, 1] (derivatives in tau).

    h0 = 1 - 10 tau^3 + 15 tau^4 - 6 tau^5 (value 1 -> 0), h1 = tau - 6 tau^3 + 8 tau^4 - 3 tau^5
    (slope 1 -> 0), h2 = (tau^2 - 3 tau^3 + 3 tau^4 - tau^5) / 2 (second derivative 1 -> 0);
    h0 and h1 have zero second derivative at tau = 0, h2 zero value and slope; all three have
    zero value, slope and second derivative at tau = 1.
    """
    t2 = tau * tau
    t3 = t2 * tau
    h0 = 1.0 - 10.0 * t3 + 15.0 * t3 * tau - 6.0 * t3 * t2
    h1 = tau - 6.0 * t3 + 8.0 * t3 * tau - 3.0 * t3 * t2
    h2 = 0.5 * (t2 - 3.0 * t3 + 3.0 * t3 * tau - t3 * t2)
    dh0, dh1, dh2 = _quintic_d(tau)
    return h0, dh0, h1, dh1, h2, dh2


def _quintic_d(tau: _Tau) -> tuple[_Tau, _Tau, _Tau]:
    """(h0', h1', h2') of the quintic basis (:func:`_quintic`) at tau (derivatives in tau)."""
    t2 = tau * tau
    t3 = t2 * tau
    return (-30.0 * t2 + 60.0 * t3 - 30.0 * t2 * t2,
            1.0 - 18.0 * t2 + 32.0 * t3 - 15.0 * t2 * t2,
            tau - 4.5 * t2 + 6.0 * t3 - 2.5 * t2 * t2)


_H0_D, _H1_D, _H2_D = _quintic_d(_GRID)
_DURATIONS = np.geomspace(CATCHUP_MIN_S, CATCHUP_MAX_S, 241)  # scanned (non-monotone peaks)


def catchup_peaks(d0: np.ndarray, dd0: np.ndarray, ddd0: np.ndarray,
                  duration_s: float) -> tuple[float, float]:
    """(max |D'| m/s, max |D''| m/s^2) of the catch-up quintic over the 65-point grid.

    With tau = (t - t0) / dur: D = d0 h0 + dd0 dur h1 + ddd0 dur^2 h2, so
    D' = d0 h0'/dur + dd0 h1' + ddd0 dur h2' and D'' = d0 h0''/dur^2 + dd0 h1''/dur + ddd0 h2''.
    """
    dur = float(duration_s)
    vx = d0[0] * _H0_D / dur + dd0[0] * _H1_D + ddd0[0] * dur * _H2_D
    vy = d0[1] * _H0_D / dur + dd0[1] * _H1_D + ddd0[1] * dur * _H2_D
    ax = d0[0] * _H0_DD / dur**2 + dd0[0] * _H1_DD / dur + ddd0[0] * _H2_DD
    ay = d0[1] * _H0_DD / dur**2 + dd0[1] * _H1_DD / dur + ddd0[1] * _H2_DD
    return float(np.max(np.hypot(vx, vy))), float(np.max(np.hypot(ax, ay)))


def catchup_duration(d0: np.ndarray, dd0: np.ndarray, accel_max_mps2: float,
                     ddd0: np.ndarray | None = None,
                     speed_max_mps: float = math.inf) -> float:
    """Shortest duration (s) of the catch-up quintic within both bounds.

    Parameters
    ----------
    d0 : np.ndarray, shape (2,)
        Initial offset y - r(t0), m.
    dd0 : np.ndarray, shape (2,)
        Initial offset rate v_car - r'(t0), m/s.
    accel_max_mps2 : float
        Bound on |D''|, m/s^2 (> 0).
    ddd0 : np.ndarray, shape (2,), or None
        Initial offset acceleration D''(t0), m/s^2 (None: 0, the follower's catch-up); it must
        be within the bound itself, or no duration is.
    speed_max_mps : float
        Bound on |D'|, m/s (> 0; inf: none), raised to |dd0| where that is larger: D'(t0) = dd0
        whatever the duration. The car's speed is then at most |r'| + this bound, so a long
        outage (a large offset) gives a longer catch-up, never a runaway speed.

    Returns
    -------
    float
        In [CATCHUP_MIN_S, CATCHUP_MAX_S]; both bounds hold on the 65-point grid of the quintic.
        The peaks need not be monotone in the duration (the ddd0 term of D' grows with it), so
        241 durations spaced geometrically are scanned and the first feasible one is refined
        by bisection against the one before it. If none is feasible, the duration of the
        smallest excess over the bounds (a bound that cannot hold is then exceeded least).
    """
    if not (accel_max_mps2 > 0.0 and math.isfinite(accel_max_mps2)):
        raise ValueError(f"catchup_duration: accel_max_mps2 must be > 0, got {accel_max_mps2!r}")
    if not speed_max_mps > 0.0:
        raise ValueError(f"catchup_duration: speed_max_mps must be > 0, got {speed_max_mps!r}")
    d0 = np.asarray(d0, dtype=np.float64)
    dd0 = np.asarray(dd0, dtype=np.float64)
    a0 = np.zeros(2) if ddd0 is None else np.asarray(ddd0, dtype=np.float64)
    v_cap = max(float(speed_max_mps), float(np.hypot(*dd0)) * (1.0 + 1e-12))

    def excess(dur: float) -> float:
        v, a = catchup_peaks(d0, dd0, a0, dur)
        return max(v / v_cap, a / accel_max_mps2)  # <= 1: within both bounds

    prev = None
    for dur in _DURATIONS:
        if excess(float(dur)) <= 1.0:
            if prev is None:
                return float(dur)
            lo, hi = prev, float(dur)  # hi feasible, lo not
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if excess(mid) <= 1.0 else (mid, hi)
            return hi
        prev = float(dur)
    return float(min(_DURATIONS, key=lambda d: excess(float(d))))


def start_accel(heading_rad: float, ref_accel: np.ndarray, accel_max_mps2: float) -> np.ndarray:
    """D''(t0) for a catch-up that starts a car from rest (a restarted leader), m/s^2.

    Standing still, the car can only move along its heading d, so the shifted reference should
    leave along d: r_c''(t0) = r''(t0) + D''(t0) = a0 d with a0 > 0 (r_c'(t0) = 0, so the
    direction of r_c' just after t0 is that of r_c''(t0): the law's M is then built along the
    heading, and the car accelerates forward, not backwards). a0 is START_ACCEL_FRAC x the
    bound, or less where needed to keep |D''(t0)| <= START_BOUND_FRAC x the bound (the rest of
    the bound is left to the offset's decay). When no a0 > 0 fits (a reference acceleration
    against the heading close to the bound), a0 = 0 and D''(t0) = -r''(t0), scaled into the
    bound if |r''(t0)| exceeds it: the start then has a backward push of the excess (never on
    the paper's reference: |r''| <= 1.6 m/s^2 against the default bound 2 m/s^2).
    """
    d = np.array((math.cos(heading_rad), math.sin(heading_rad)))
    r2 = np.asarray(ref_accel, dtype=np.float64)
    cap = START_BOUND_FRAC * float(accel_max_mps2)
    along = float(r2 @ d)
    perp2 = max(0.0, float(r2 @ r2) - along * along)
    a0_max = along + math.sqrt(cap * cap - perp2) if perp2 <= cap * cap else -math.inf
    if a0_max > 0.0:
        return min(START_ACCEL_FRAC * float(accel_max_mps2), a0_max) * d - r2
    n = float(np.hypot(*r2))
    return -r2 * (min(1.0, float(accel_max_mps2) / n) if n > 0.0 else 0.0)


@dataclass(slots=True)
class CatchUp:
    """The decaying offset D(t) of the catch-up (module docstring), from t0 for ``duration_s``.

    Attributes
    ----------
    t0_s : float
        Start (the resume tick), s.
    d0 : np.ndarray, shape (2,)
        D(t0), m.
    dd0 : np.ndarray, shape (2,)
        D'(t0), m/s.
    duration_s : float
        Length of the catch-up, s.
    ddd0 : np.ndarray, shape (2,)
        D''(t0), m/s^2 (zero for a follower's catch-up; ``start_accel`` for a restart).
    """

    t0_s: float
    d0: np.ndarray
    dd0: np.ndarray
    duration_s: float
    ddd0: np.ndarray = field(default_factory=lambda: np.zeros(2))

    @classmethod
    def plan(cls, t0_s: float, d0: np.ndarray, dd0: np.ndarray, accel_max_mps2: float,
             ddd0: np.ndarray | None = None, speed_max_mps: float = math.inf) -> CatchUp:
        """The catch-up from offset d0 (m), offset rate dd0 (m/s) and offset acceleration ddd0
        (m/s^2, default 0) with |D''| and |D'| bounded (:func:`catchup_duration`)."""
        d0 = np.array(d0, dtype=np.float64)
        dd0 = np.array(dd0, dtype=np.float64)
        a0 = np.zeros(2) if ddd0 is None else np.array(ddd0, dtype=np.float64)
        dur = catchup_duration(d0, dd0, accel_max_mps2, a0, speed_max_mps)
        return cls(float(t0_s), d0, dd0, dur, a0)

    def done(self, t_s: float) -> bool:
        """True once t_s is at or past the end of the catch-up."""
        return t_s >= self.t0_s + self.duration_s

    def offset(self, t_s: float) -> tuple[float, float, float, float]:
        """(Dx, Dy, Dx', Dy') at t_s, m and m/s (zero from the end on, as :meth:`done`)."""
        dur = self.duration_s
        if t_s >= self.t0_s + dur:
            return 0.0, 0.0, 0.0, 0.0
        tau = (t_s - self.t0_s) / dur
        tau = max(tau, 0.0)
        h0, dh0, h1, dh1, h2, dh2 = _quintic(tau)
        d0x, d0y = self.d0.tolist()
        v0x, v0y = self.dd0.tolist()
        a0x, a0y = self.ddd0.tolist()
        d2 = dur * dur
        return (d0x * h0 + v0x * dur * h1 + a0x * d2 * h2,
                d0y * h0 + v0y * dur * h1 + a0y * d2 * h2,
                d0x * dh0 / dur + v0x * dh1 + a0x * dur * dh2,
                d0y * dh0 / dur + v0y * dh1 + a0y * dur * dh2)

    def accel(self, t_s: float) -> tuple[float, float]:
        """(Dx'', Dy'') at t_s, m/s^2 (zero after the end; |D''| <= the planned bound)."""
        dur = self.duration_s
        if t_s >= self.t0_s + dur:
            return 0.0, 0.0
        h0, h1, h2 = _quintic_dd(max((t_s - self.t0_s) / dur, 0.0))
        d2 = dur * dur
        return (float(self.d0[0]) * h0 / d2 + float(self.dd0[0]) * h1 / dur
                + float(self.ddd0[0]) * h2,
                float(self.d0[1]) * h0 / d2 + float(self.dd0[1]) * h1 / dur
                + float(self.ddd0[1]) * h2)


class SafeStop:
    """Dead-reckoned coast and stop along the current path (module docstring).

    Parameters
    ----------
    rest_decel_mps2 : float
        Longitudinal deceleration bound in rest, m/s^2 (> 0).
    rest_lat_accel_mps2 : float
        Lateral acceleration bound s^2 |kappa|, m/s^2 (> 0).

    Attributes
    ----------
    active : bool
        True between :meth:`enter` and :meth:`leave`.
    speed_mps : float
        Dead-reckoned speed s, m/s (>= 0).
    entry_speed_mps : float
        s0 at the last entry, m/s.
    heading_rad : float
        Dead-reckoned heading, rad.
    curvature_per_m : float
        kappa kept for the stop (clipped), 1/m.
    """

    def __init__(self, rest_decel_mps2: float, rest_lat_accel_mps2: float) -> None:
        for name, val in (("rest_decel_mps2", rest_decel_mps2),
                          ("rest_lat_accel_mps2", rest_lat_accel_mps2)):
            if not (val > 0.0 and math.isfinite(val)):
                raise ValueError(f"{name} must be finite and > 0, got {val!r}")
        self._decel = float(rest_decel_mps2)
        self._lat = float(rest_lat_accel_mps2)
        self.active = False
        self.speed_mps = 0.0
        self.entry_speed_mps = 0.0
        self.heading_rad = 0.0
        self.curvature_per_m = 0.0
        self._kappa_f = 0.0  # filtered curvature of the law's commands while tracking
        self._cap = math.inf  # speed cap s_cap of the current stop, m/s

    def observe_command(self, speed_mps: float, w_radps: float, dt_s: float) -> None:
        """Feed one tracking tick's speed estimate (m/s) and commanded w (rad/s) to the filter."""
        if speed_mps > 1e-6 and math.isfinite(w_radps):
            k = w_radps / speed_mps
            alpha = min(1.0, dt_s / CURVATURE_TAU_S)
            self._kappa_f += alpha * (k - self._kappa_f)

    def enter(self, speed_mps: float, heading_rad: float, cap_mps: float = math.inf) -> None:
        """Start a stop at the estimated speed (m/s, floored at 0) and heading (rad); the speed
        is brought down to ``cap_mps`` (the last fresh tick's estimate, m/s) first."""
        s0 = max(0.0, float(speed_mps)) if math.isfinite(speed_mps) else 0.0
        self._cap = max(0.0, float(cap_mps)) if not math.isnan(cap_mps) else math.inf
        self.active = True
        self.speed_mps = s0
        self.entry_speed_mps = s0
        self.heading_rad = float(heading_rad)
        k = self._kappa_f
        if s0 > 0.0:
            k_max = self._lat / (s0 * s0)
            k = max(-k_max, min(k_max, k))
        self.curvature_per_m = k

    def command(
        self, decelerate: bool, dt_s: float, observed_speed_mps: float = math.inf
    ) -> tuple[float, float]:
        """(a m/s^2, w rad/s) for the next hold of dt_s, and dead-reckon s and theta over it.

        ``observed_speed_mps``: the observer's own-speed estimate s_obs (module docstring).
        """
        s = self.speed_mps
        if s > self._cap:
            a = -min(self._decel, (s - self._cap) / dt_s)
        elif decelerate:
            s_obs = observed_speed_mps if math.isfinite(observed_speed_mps) else s
            s_m = min(s, max(0.0, s_obs))
            a = -min(self._decel, s_m / REST_TAU_S)
        else:
            a = 0.0
        w = self.curvature_per_m * s
        self.heading_rad += w * dt_s
        self.speed_mps = max(0.0, s + a * dt_s)
        return a, w

    def velocity(self) -> tuple[float, float]:
        """Dead-reckoned velocity (vx, vy), m/s."""
        s = self.speed_mps
        return s * math.cos(self.heading_rad), s * math.sin(self.heading_rad)

    def leave(self) -> None:
        """End the stop (the law takes over)."""
        self.active = False
