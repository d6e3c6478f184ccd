"""A law that needs only an estimate of the car's own motion: everything but its command.

The cars measure only their position (the paper's premise). A law written for a car whose
heading and speed are known (Kanayama's, the l-psi law) or that needs its velocity (dynamic
feedback linearisation) gets them here from a linear observer of the tracking error
e = y - r (r: the tick's tracked reference), the double integrator e'' = b with b the flat
acceleration of the applied input less the reference's, per axis:

    e1' = e2 + l1 (e - e1),   e2' = b + l0 (e - e1),   b = a d + s w d_perp - r''

eq. (7) with no disturbance states (p = 0: ``agents.observer.GPIObserver``, exactly
discretised), poles (s + wn)^2 (``observer_wn_radps``), for the input (a, w) at the estimated
speed s = |v_hat| along the heading estimate d = v_hat / s; p_hat = r + e1, v_hat = r' + e2
(v_hat = e2 while the reference stands still, ``Target.held``). On the tracking error, not on
the position: the observer holds its input over a tick, and a position moving at 2 m/s held
for 1 ms puts the estimate half a tick (1 mm) behind (the leader's ``observer_on`` choice in
equations.md). The heading estimate is held while s < s_min (flagged as the law's ``s_min``
guard). The observer starts at the measured error with the reference's velocity (the GPI laws'
choice 3), restarts from the car's odometry after a frozen computer (at the next tick, which
has the reference), and keeps running while the runtime stops the car.

A subclass implements :meth:`EstimatingLaw.command` and reads the tick's estimate from
``position``, ``velocity_hat``, ``speed_hat`` and ``direction``; :func:`reference_motion` turns the
tick's ``Target`` into the reference's heading, speed, turn rate and acceleration,
:func:`reference_acceleration` gives its r'', and
:func:`speed_input` realises a kinematic law's speed command through the car's dynamic
extension v' = a.

Telemetry: ``e1x_hat, e1y_hat`` the estimated tracking error (m), ``e2x_hat, e2y_hat`` its rate
(m/s), ``z1x, z1y`` NaN (no disturbance estimate), ``clutch`` 1.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from agents.config import CarConfig, ObserverDesign
from agents.control_output import elapsed_s
from agents.controller import LawOutput, Target
from agents.flatness import TINY_SPEED, direction_or, flat_from_u, observed_b
from agents.gains import observer_gains
from agents.observer import GPIObserver


def wrap_angle(a: float) -> float:
    """a (rad) wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def reference_motion(target: Target, fallback: tuple[float, float]
                     ) -> tuple[float, float, float, float]:
    """(theta_r rad, v_r m/s, w_r rad/s, v_r' m/s^2) of the tracked reference of a tick.

    From its velocity r' = (dpx, dpy) and acceleration r'' (``ddp`` + the catch-up's
    ``offset_dd``; 0 where not given): theta_r = atan2(r'), v_r = |r'|,
    w_r = (r' x r'') / v_r^2, v_r' = (r' . r'') / v_r. A reference that stands still (``held``,
    or |r'| of no direction) has v_r = w_r = v_r' = 0 and the heading of r' (else ``fallback``,
    a unit vector).
    """
    dx, dy = target.dpx, target.dpy
    v = math.hypot(dx, dy)
    if v <= TINY_SPEED:
        return math.atan2(fallback[1], fallback[0]), 0.0, 0.0, 0.0
    theta = math.atan2(dy, dx)
    if target.held:
        return theta, 0.0, 0.0, 0.0
    ax, ay = target.ddpx, target.ddpy
    if not (math.isfinite(ax) and math.isfinite(ay)):
        ax = ay = 0.0
    ax += target.offset_ddx
    ay += target.offset_ddy
    return theta, v, (dx * ay - dy * ax) / (v * v), (dx * ax + dy * ay) / v


def reference_acceleration(target: Target) -> tuple[float, float]:
    """The tracked reference's acceleration r'' (m/s^2): the fit's (the leader's p*'') plus the
    catch-up's D''; 0 where not given or while the reference stands still (``held``)."""
    ax, ay = target.ddpx, target.ddpy
    if target.held or not (math.isfinite(ax) and math.isfinite(ay)):
        return target.offset_ddx, target.offset_ddy
    return ax + target.offset_ddx, ay + target.offset_ddy


def speed_input(v_cmd_mps: float, dv_ref_mps2: float, speed_hat_mps: float,
                gain_per_s: float) -> float:
    """a (m/s^2) of the dynamic extension v' = a that realises a kinematic speed command:
    a = v_r' + k_v (v_cmd - v_hat), the reference's acceleration fed forward."""
    return dv_ref_mps2 + gain_per_s * (v_cmd_mps - speed_hat_mps)


class EstimatingLaw:
    """Base of a law that needs the car's own position, velocity and heading (module
    docstring): implements ``agents.controller.Controller`` but for :meth:`command`.

    Parameters
    ----------
    cfg : CarConfig
        The car (``s_min_mps``: the heading estimate is held below this speed).
    observer_wn_radps : float
        Poles of the observer, (s + wn)^2, rad/s.

    Attributes
    ----------
    observer : GPIObserver
        n = 2, p = 0, on the tracking error e = y - r: rows e_hat, e2_hat.
    position, velocity_hat, direction : (float, float)
        This tick's estimates (m, m/s, unit vector), before :meth:`command`.
    speed_hat : float
        |v_hat|, m/s.
    heading_held : bool
        The heading estimate is the last one (speed below s_min).
    extra : tuple of float
        The values of ``columns`` :meth:`command` sets for this tick.
    """

    columns: ClassVar[tuple[str, ...]] = ()
    needs_acceleration = True

    def __init__(self, cfg: CarConfig, observer_wn_radps: float) -> None:
        design = ObserverDesign(zeta=1.0, wn_radps=observer_wn_radps, p_radps=observer_wn_radps,
                                disturbance_order=0)
        self.cfg = cfg
        self.observer = GPIObserver(observer_gains(design, n=2), n=2, axes=2)
        self.s_min = float(cfg.s_min_mps)
        self._t_prev: float | None = None
        self._y_prev = np.zeros(2)
        self._b_prev = np.zeros(2)
        self._m = (1.0, 1.0, 0.0, 0.0, 0.0)  # the tick's (s, d, r'') for `limited`
        self._dir = (1.0, 0.0)
        self._pending: tuple[float, float] | None = None  # odometry velocity after a resync
        self._out = LawOutput()
        self._nan2 = np.full(2, math.nan)
        self._nan_extra = (math.nan,) * len(self.columns)
        self.position = (0.0, 0.0)
        self.velocity_hat = (0.0, 0.0)
        self.direction = (1.0, 0.0)
        self.speed_hat = 0.0
        self.heading_held = False
        self.extra: tuple[float, ...] = self._nan_extra

    def command(self, t_s: float, dt_s: float, y: np.ndarray, target: Target
                ) -> tuple[float, float]:
        """The law: (a m/s^2, w rad/s) for this tick from y (m), the estimates and target."""
        raise NotImplementedError

    def _set_dir(self, vx: float, vy: float) -> None:
        self._dir = direction_or(vx, vy, self._dir)

    # -------------------------------------------------------------- the protocol
    def start(self, t_s: float, y: np.ndarray, target: Target) -> None:
        """The observer at the measured error with the reference's velocity (e2 = 0)."""
        self.observer.reset(y - target.p, 0.0)
        self._set_dir(float(target.dp[0]), float(target.dp[1]))
        self._t_prev = None

    def resync(self, t_s: float, y: np.ndarray, velocity: tuple[float, float],
               heading_rad: float) -> None:
        """No integration over the gap; the car's odometry velocity (and heading) becomes the
        estimate at this tick's reference (:meth:`_apply_pending`)."""
        self._pending = (float(velocity[0]), float(velocity[1]))
        self._dir = (math.cos(heading_rad), math.sin(heading_rad))
        self._t_prev = None

    def restart(self, t_s: float, y: np.ndarray, velocity: tuple[float, float],
                heading_rad: float | None) -> None:
        """Zero error on a reference the runtime put onto the car (e = 0, e2 = 0)."""
        self._pending = None
        self.observer.reset(np.zeros(2), 0.0)
        if heading_rad is not None:
            self._dir = (math.cos(heading_rad), math.sin(heading_rad))

    def _apply_pending(self, y: np.ndarray, target: Target) -> None:
        """After a resync: e1 = y - r, e2 = the odometry velocity - r' (0 if r stands still)."""
        if self._pending is None:
            return
        vx, vy = self._pending
        if not target.held:
            vx, vy = vx - target.dpx, vy - target.dpy
        self.observer.reset(np.array((float(y[0]) - target.px, float(y[1]) - target.py)),
                            np.array((vx, vy)))
        self._pending = None

    def _observe(self, y: np.ndarray, target: Target, a: float, w: float, s: float,
                 dx: float, dy: float) -> None:
        """(y, b) for the interval that starts: e = y - r and b = M(v_g) u - r'' for the input
        u = (a, w) at speed s (m/s) along (dx, dy)."""
        rax, ray = reference_acceleration(target)
        self._y_prev[0], self._y_prev[1] = float(y[0]) - target.px, float(y[1]) - target.py
        bx, by = flat_from_u(a, w, s, dx, dy)
        self._b_prev[0], self._b_prev[1] = bx - rax, by - ray
        self._m = (s, dx, dy, rax, ray)

    def limited(self, u_applied: tuple[float, float]) -> None:
        """b = M(v_g) u_applied - r'' through the tick's M: the observer sees what the car did."""
        observed_b(self._b_prev, self._m, u_applied)

    def advance(self, t_s: float) -> None:
        """The observer over the interval that just ended, (y, b) held."""
        if self._t_prev is not None:
            self.observer.step(elapsed_s(type(self).__name__, self._t_prev, t_s),
                               self._y_prev, self._b_prev)
        self._t_prev = float(t_s)

    def control(self, t_s: float, dt_s: float, y: np.ndarray, target: Target) -> LawOutput:
        """Estimates, :meth:`command`, and b for the observer."""
        self._apply_pending(y, target)
        xi = self.observer.xi
        (ex, ey), (e2x, e2y) = xi.tolist()
        px, py = target.px + ex, target.py + ey
        vx, vy = (e2x, e2y) if target.held else (target.dpx + e2x, target.dpy + e2y)
        s = math.hypot(vx, vy)
        if not (math.isfinite(s) and math.isfinite(px) and math.isfinite(py)):
            raise ValueError(f"{type(self).__name__}: non-finite estimate")
        held = s < self.s_min
        if not held:
            self._dir = (vx / s, vy / s)
        dx, dy = self._dir
        self.position, self.velocity_hat, self.direction = (px, py), (vx, vy), (dx, dy)
        self.speed_hat, self.heading_held = s, held
        a, w = self.command(t_s, dt_s, y, target)
        a, w = float(a), float(w)
        if target.no_speed_up and a > 0.0:
            a = 0.0
        self._observe(y, target, a, w, s, dx, dy)
        out = self._out
        out.u = np.array([a, w])
        out.e_hat, out.e2_hat, out.z1, out.c = xi[0], xi[1], self._nan2, 1.0
        out.guard_s_min = held
        out.guard_reversal = vx * target.dpx + vy * target.dpy < 0.0
        out.velocity, out.speed_mps, out.extra = (vx, vy), s, self.extra
        return out

    def hold(self, t_s: float, y: np.ndarray, target: Target, u: tuple[float, float],
             speed_mps: float, direction: tuple[float, float]) -> LawOutput:
        """The runtime drives: b = a d + s w d_perp of its input, less r''."""
        self._apply_pending(y, target)
        a, w = u
        dx, dy = direction
        s = speed_mps
        self._observe(y, target, a, w, s, dx, dy)
        if s > TINY_SPEED:
            self._dir = (dx, dy)
        xi = self.observer.xi
        out = self._out
        out.e_hat, out.e2_hat, out.z1 = xi[0], xi[1], self._nan2
        out.guard_s_min = out.guard_reversal = False
        out.extra = self._nan_extra
        return out

    def velocity(self, ref_dp: np.ndarray | None) -> tuple[float, float]:
        """v_hat = e2_hat + r' (e2_hat while the reference stands still), m/s."""
        vx, vy = self.observer.xi[1].tolist()
        if ref_dp is not None:
            vx, vy = vx + float(ref_dp[0]), vy + float(ref_dp[1])
        return vx, vy

    def heading(self) -> tuple[float, float]:
        """The heading estimate (the last one of a speed >= s_min)."""
        return self._dir
