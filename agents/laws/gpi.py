"""The paper's laws through the protocol: the leader's eq. (13)-(15), the follower's (22)-(25).

Both are ``agents.controller.Controller`` implementations: a GPI observer (eq. (7),
``agents/observer.py``) per car, exactly discretised, a clutch (eq. (28), (29)) and the law. The
runtime (``agents/leader.py``, ``agents/follower.py``) hands them the reference of each tick
(``Target``) and keeps the catch-up, the outage policy and the guard counters; these classes
own the observer, the clutch origin and the heading estimate, and report the observer's known
input term b (columns ``bx_mps2, by_mps2``: what ``formation/analysis/observer_truth.py`` needs to
compute the true value of z1).

Leader, eq. (13)-(15), per axis, with c = clutch(t - t0, eps):

    v_sm  = c (v_hat - p*') + p*'              choice 1, ``clutch="velocity_error"`` (default)
    v_sm  = c v_hat                            ``clutch="literal"``
    a_vec = p*'' - k1 (v_sm - p*') - k0 (y - p*)  [- c z1 with ``cancel_disturbance``]
    u     = (a, w) = M_inv(v_g) a_vec,   v_g = guard_speed(v_M, s_min) (agents.flatness)

v_M is the velocity M is built from (``m_from``): ``"v_sm"`` (default, equations.md) in the law
and in the observer's b = M(v_g) u; ``"e2_hat"``: the unsmoothed v_hat (x_hat_2L of the paper,
the literal reading of eq. (13), (14)); the two differ only during the clutch. Measured on the
paper scenario (1 kHz, tracking-error observer): max error after the clutch 0.171 m ("v_sm") vs
0.152 m ("e2_hat"), RMS 1.63e-2 vs 1.36e-2 m; both reach round-off on the circle.

The leader's observer (``observer_on``): ``"tracking_error"`` (default) runs on e = y - p* with
b = a_vec - p*'' and v_hat = e2_hat + p*' (on a reference the car can follow exactly the held
terms are zero: round-off steady error); ``"position"``: the paper's observer on the raw position
with b = a_vec and v_hat = e2_hat (holding the feed-forward over a tick leaves about a mm). Both
start (choice 3) with e1 = the measured value, a zero velocity-*error* estimate and z = 0.

Follower, eq. (22)-(25), (28), (29), per axis, with r = p_{k-1}(t - T), r' reconstructed from the
predecessor's samples (``agents/delayed_reference.py``) and c = clutch(t - t_c, eps):

    e      = y - r                       measured tracking error (y: own measured position)
    e2s    = c e2_hat,  z1s = c z1       clutched estimates (28), (29)
    v_hat  = e2s + r'                    eq. (23)
    a_vec  = -z1s - k1 e2s - k0 e        eq. (22)
    u      = (a, w) = M_inv(v_g) a_vec,  v_g = guarded v_M

Deviation: eq. (23) as extracted reads x_hat_F' = e2xus + x*_L'(t - T); the star and the
subscript are typos (equations.md, "Fixes"). The observers (25) run on e per axis with
b = [M(v_g) u]_axis = a_vec (the same M in the law and in the observer). Options
(``FollowerOptions``): ``m_from = "unclutched"`` builds M from e2_hat + r' (more robust far from
the reference and in chains); ``use_disturbance = False`` builds the observer without z states
(p = 0) and drops z1 from the law (what the GPI internal model buys; the z1 columns are then 0);
``feedforward = "reference_acceleration"`` adds the fit's p''_{k-1} (``Target.ddpx``, interior
references only) to a_vec, and b stays the feedback part.

Guards (flagged; the runtime counts them): ``s_min`` when |v_M| < s_min (M is built from v_M
raised to s_min in its own direction; a v_M of no direction takes the heading estimate: the
follower's last M direction, the leader's restart heading); ``reversal`` when v_M points
backwards along the reference (v_M . r' < 0): counted only, the plant's speed floor is what
keeps a car from reversing.

Per-tick ordering (a sampled-data model of the loop must reproduce it)
-----------------------------------------------------------------------
At tick k, time t_k, with measurement y_k (of the position at t_k):

1. ``advance``: if a previous tick exists, advance the observer over the actual elapsed time
   dt = t_k - t_{k-1} with (y_{k-1}, b_{k-1}) held (exact ZOH). A late tick thus uses its true
   elapsed time, which only becomes known at t_k; the planned hold ``dt_s`` is not used.
2. ``control``: read e1, e2, z1 = xi_k (built from y_0..y_{k-1}), the clutch c(t_k), and
   compute u_k from xi_k and the *current* measurement y_k (the proportional term -k0 e_k).
3. The caller applies u_k at t_k and holds it over [t_k, t_{k+1}] (no one-tick delay).
4. (y_k, b_k) are kept for step 1 of tick k+1 (``hold``: b_k from the input the runtime applied).

In discrete form: xi_{k+1} = Ad(t_{k+1} - t_k) xi_k + Bd b_k + Ld y_k, u_k = f(xi_k, y_k, t_k).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import ClassVar

import numpy as np

from agents.clutch import clutch
from agents.config import CarConfig
from agents.control_output import elapsed_s
from agents.controller import LawOutput, Target
from agents.flatness import TINY_SPEED, direction_or, guard_speed_xy, observed_b, u_from_flat
from agents.gains import controller_gains, observer_gains
from agents.observer import GPIObserver
from linklog.column import Column, column_names

#: The GPI laws' own telemetry columns: the observer's known input term b(t) of eq. (7).
B_SCHEMA: tuple[Column, ...] = (
    Column("bx_mps2", "m/s^2", "GPI laws: the observer's known input term b(t) of eq. (7), x"),
    Column("by_mps2", "m/s^2", "GPI laws: the observer's known input term b(t) of eq. (7), y"),
)
B_COLUMNS: tuple[str, ...] = column_names(B_SCHEMA)


class GPILeaderLaw:
    """Eq. (13)-(15): the leader's GPI law (module docstring; pure: no clock, no I/O).

    Parameters
    ----------
    cfg : CarConfig
        role "leader"; uses ``observer``, ``controller``, ``clutch_eps_s``, ``s_min_mps`` and
        ``leader`` (options, checked by ``agents.config`` when cfg was built).

    Attributes
    ----------
    observer : GPIObserver
        On the tracking error y - p* (default) or the position.
    k0, k1 : float
    """

    columns: ClassVar[tuple[str, ...]] = B_COLUMNS
    schema: ClassVar[tuple[Column, ...]] = B_SCHEMA
    needs_acceleration = True

    def __init__(self, cfg: CarConfig) -> None:
        if cfg.role != "leader":
            raise ValueError(f"LeaderController needs role 'leader', got {cfg.role!r}")
        opts = cfg.leader
        self.cfg = cfg
        self.k0, self.k1 = controller_gains(cfg.controller)
        self.observer = GPIObserver(observer_gains(cfg.observer, n=2), n=2, axes=2)
        self._on_error = opts.observer_on == "tracking_error"
        self._literal = opts.clutch == "literal"
        self._cancel = bool(opts.cancel_disturbance)
        self._m_from_v_hat = opts.m_from == "e2_hat"
        self._eps = float(cfg.clutch_eps_s)
        self._s_min = float(cfg.s_min_mps)
        self._t0 = 0.0  # clutch origin (start or restart), s
        self._t_prev: float | None = None
        self._y_prev = np.zeros(2)
        self._b_prev = np.zeros(2)
        self._m = (1.0, 1.0, 0.0, 0.0, 0.0)  # the tick's M(v_g) for `limited` (observed_b)
        self._fallback = (1.0, 0.0)  # direction of a v_M of exactly zero (guard_speed_xy)
        self._out = LawOutput()

    def start(self, t_s: float, y: np.ndarray, target: Target) -> None:
        """Choice 3: the observer at the measured value, zero velocity error, z = 0."""
        if self._on_error:
            self.observer.reset(y - target.p, 0.0)
        else:
            self.observer.reset(y, target.dp)
        self._t0 = float(t_s)
        self._t_prev = None

    def resync(self, t_s: float, y: np.ndarray, velocity: tuple[float, float],
               heading_rad: float) -> None:
        """No integration over the frozen interval (``restart`` follows: the catch-up)."""
        self._t_prev = None

    def restart(self, t_s: float, y: np.ndarray, velocity: tuple[float, float],
                heading_rad: float | None) -> None:
        """Zero error on the shifted reference r_c = p* + D (e1 = 0, e2 = 0, z = 0; on the
        position: y and the car's velocity); the clutch restarts at t_s."""
        if self._on_error:
            self.observer.reset(np.zeros(2), 0.0)
        else:
            self.observer.reset(y, np.asarray(velocity, dtype=np.float64))
        if heading_rad is not None:
            self._fallback = (math.cos(heading_rad), math.sin(heading_rad))
        self._t0 = float(t_s)
        self._t_prev = None

    def advance(self, t_s: float) -> None:
        """Step 1: the observer over the interval that just ended (actual elapsed time)."""
        if self._t_prev is not None:
            self.observer.step(elapsed_s("LeaderController", self._t_prev, t_s), self._y_prev,
                               self._b_prev)
        self._t_prev = float(t_s)

    def control(self, t_s: float, dt_s: float, y: np.ndarray, target: Target) -> LawOutput:
        """Step 2: eq. (13) with the estimates xi_k and the measurement y_k."""
        c = clutch(t_s - self._t0, self._eps)
        e1, e2, z1 = self.observer.estimates()
        # Scalar arithmetic per axis (cheaper than numpy on shape-(2,) arrays).
        px, py, dpx, dpy = target.px, target.py, target.dpx, target.dpy
        ddpx, ddpy = target.ddpx, target.ddpy
        if target.shifted:  # a restart's catch-up: track r_c = p* + D, feed-forward p*'' + D''
            ddpx, ddpy = ddpx + target.offset_ddx, ddpy + target.offset_ddy
        yx, yy = float(y[0]), float(y[1])
        e2x, e2y = float(e2[0]), float(e2[1])
        if self._on_error:  # v_hat = e2_hat + p*'
            vhx, vhy = e2x + dpx, e2y + dpy
        else:  # v_hat = e2_hat
            vhx, vhy = e2x, e2y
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
        ax = ddpx - k1 * (vsx - dpx) - k0 * (yx - px)  # eq. (13)
        ay = ddpy - k1 * (vsy - dpy) - k0 * (yy - py)
        if self._cancel:
            ax -= c * float(z1[0])
            ay -= c * float(z1[1])
        u = u_from_flat(vgx, vgy, s, ax, ay)  # M_inv(v_g) a_vec, eq. (18), (19)
        # Step 4: the observer's b = M(v_g) u = a_vec (the same M in law and observer).
        yp, bp = self._y_prev, self._b_prev
        if self._on_error:
            bx, by = ax - ddpx, ay - ddpy
            yp[0], yp[1] = yx - px, yy - py
            self._m = (s, vgx / s, vgy / s, ddpx, ddpy)
        else:
            bx, by = ax, ay
            yp[0], yp[1] = yx, yy
            self._m = (s, vgx / s, vgy / s, 0.0, 0.0)
        bp[0], bp[1] = bx, by
        out = self._out
        out.u, out.e_hat, out.e2_hat, out.z1, out.c = u, e1, e2, z1, c
        out.guard_s_min, out.guard_reversal = s_acted, reversal
        out.velocity, out.speed_mps, out.extra = (vhx, vhy), s, (bx, by)
        return out

    def hold(self, t_s: float, y: np.ndarray, target: Target, u: tuple[float, float],
             speed_mps: float, direction: tuple[float, float]) -> LawOutput:
        """Not used: the leader's runtime never stops the car (the leader has no outage)."""
        raise NotImplementedError("the leader's runtime has no safe stop")

    def limited(self, u_applied: tuple[float, float]) -> None:
        """b = M(v_g) u_applied (less p*'' on the tracking error), also in the telemetry."""
        observed_b(self._b_prev, self._m, u_applied)
        self._out.extra = (float(self._b_prev[0]), float(self._b_prev[1]))

    def velocity(self, ref_dp: np.ndarray | None) -> tuple[float, float]:
        """v_hat: e2_hat (+ p*' on the tracking error), m/s."""
        e2 = self.observer.e2_hat.tolist()
        if self._on_error and ref_dp is not None:
            return e2[0] + float(ref_dp[0]), e2[1] + float(ref_dp[1])
        return e2[0], e2[1]

    def heading(self) -> tuple[float, float]:
        """The restart heading (the direction of a v_M of exactly zero)."""
        return self._fallback


class GPIFollowerLaw:
    """Eq. (22)-(25), (28), (29): the follower's GPI law (module docstring).

    Parameters
    ----------
    cfg : CarConfig
        role "follower"; uses ``observer``, ``controller``, ``clutch_eps_s``, ``s_min_mps`` and
        ``follower`` (options).

    Attributes
    ----------
    observer : GPIObserver
        On e = y - r; order n + p = 5 by default, 2 with ``use_disturbance = False``.
    k0, k1 : float
    """

    columns: ClassVar[tuple[str, ...]] = B_COLUMNS
    schema: ClassVar[tuple[Column, ...]] = B_SCHEMA

    def __init__(self, cfg: CarConfig) -> None:
        if cfg.role != "follower":
            raise ValueError(f"FollowerController needs role 'follower', got {cfg.role!r}")
        opts = cfg.follower
        self.cfg = cfg
        self.k0, self.k1 = controller_gains(cfg.controller)
        self._use_z = bool(opts.use_disturbance)
        design = cfg.observer
        if not self._use_z:
            design = replace(design, disturbance_order=0, poles=None)
        self.observer = GPIObserver(observer_gains(design, n=2), n=2, axes=2)
        # disturbance_order = 0 is the z = 0 loop too (no z1 state to use)
        self._use_z = self._use_z and self.observer.p >= 1
        self._unclutched = opts.m_from == "unclutched"
        if opts.feedforward not in ("none", "reference_acceleration"):
            raise ValueError(f"unknown follower feedforward option {opts.feedforward!r}")
        self._ff = opts.feedforward == "reference_acceleration"
        self.needs_acceleration = self._ff
        self._eps = float(cfg.clutch_eps_s)
        self._s_min = float(cfg.s_min_mps)
        self._tc = 0.0  # clutch origin (start or last re-engagement), s
        self._t_prev: float | None = None
        self._y_prev = np.zeros(2)
        self._b_prev = np.zeros(2)
        self._m = (1.0, 1.0, 0.0, 0.0, 0.0)  # the tick's M(v_g) for `limited` (observed_b)
        self._dir = (1.0, 0.0)  # unit direction of the last M (heading estimate)
        self._zero2 = np.zeros(2)
        self._out = LawOutput()

    def _set_dir(self, vx: float, vy: float) -> None:
        self._dir = direction_or(vx, vy, self._dir)

    def start(self, t_s: float, y: np.ndarray, target: Target) -> None:
        """Choice 3: the observer at the measured error, zero velocity error, z = 0."""
        self.observer.reset(y - target.p, 0.0)
        self._set_dir(float(target.dp[0]), float(target.dp[1]))
        self._tc = float(t_s)
        self._t_prev = None

    def resync(self, t_s: float, y: np.ndarray, velocity: tuple[float, float],
               heading_rad: float) -> None:
        """No integration over the frozen interval; M's direction from the car's velocity."""
        self._t_prev = None
        self._set_dir(*velocity)

    def restart(self, t_s: float, y: np.ndarray, velocity: tuple[float, float],
                heading_rad: float | None) -> None:
        """Zero error on the shifted reference (e = y - (r + D) = 0, e2 = 0, z = 0); the clutch
        restarts at t_s (the disturbance estimate z starts at 0)."""
        self.observer.reset(np.zeros(2), np.zeros(2))
        if heading_rad is not None:
            self._dir = (math.cos(heading_rad), math.sin(heading_rad))
        self._tc = float(t_s)

    def advance(self, t_s: float) -> None:
        """Step 1: the observer over the interval that just ended (actual elapsed time)."""
        if self._t_prev is not None:
            self.observer.step(elapsed_s("FollowerController", self._t_prev, t_s),
                               self._y_prev, self._b_prev)
        self._t_prev = float(t_s)

    def control(self, t_s: float, dt_s: float, y: np.ndarray, target: Target) -> LawOutput:
        """Step 2: eq. (22), (23) with the estimates xi_k and the measured error e_k."""
        xi = self.observer.xi
        c = clutch(t_s - self._tc, self._eps)
        xl = xi.tolist()
        e2x, e2y = xl[1]
        z1x, z1y = xl[2] if self._use_z else (0.0, 0.0)
        yx, yy = y.tolist()
        ex = yx - target.px  # e = y - r
        ey = yy - target.py
        rdpx, rdpy = target.dpx, target.dpy
        # held, the reference point stands still: no rate in v_hat
        rdx, rdy = (0.0, 0.0) if target.held else (rdpx, rdpy)
        if self._unclutched:
            vx, vy = e2x + rdx, e2y + rdy
        else:
            vx, vy = c * e2x + rdx, c * e2y + rdy  # eq. (23)
        ax = -c * z1x - self.k1 * c * e2x - self.k0 * ex  # eq. (22)
        ay = -c * z1y - self.k1 * c * e2y - self.k0 * ey
        fx = fy = 0.0
        if self._ff and target.interior:
            fx, fy = target.ddpx, target.ddpy
            if not (math.isfinite(fx) and math.isfinite(fy)):
                fx = fy = 0.0
        # Guards.
        s = math.hypot(vx, vy)
        if not math.isfinite(s):
            raise ValueError(f"FollowerController.step: non-finite velocity estimate {[vx, vy]}")
        s_acted = s < self._s_min
        if s_acted:  # the guard, with the last heading for a velocity of no direction
            vx, vy = guard_speed_xy(vx, vy, s, self._s_min, self._dir, TINY_SPEED)
            s = self._s_min
        reversal = (vx * rdpx + vy * rdpy) < 0.0
        self._dir = (vx / s, vy / s)
        # u = M_inv(v_g) (a_vec + a_ff), eq. (18), (19); the observer's b is the feedback part
        # a_vec only (its disturbance is then the residual a_ff - r'', not -r'').
        tx = ax + fx
        ty = ay + fy
        self._m = (s, vx / s, vy / s, fx, fy)  # M(v_g) and the part of M u not in b
        u = u_from_flat(vx, vy, s, tx, ty)
        w = float(u[1])
        if target.no_speed_up and u[0] > 0.0:
            # the outage rule: a = 0; b is the flat acceleration then applied
            u[0] = 0.0
            dx, dy = vx / s, vy / s
            ax, ay = -s * w * dy, s * w * dx
        self._y_prev[0] = ex
        self._y_prev[1] = ey
        self._b_prev[0] = ax
        self._b_prev[1] = ay
        out = self._out
        out.u, out.e_hat, out.e2_hat = u, xi[0], xi[1]
        out.z1 = xi[2] if self._use_z else self._zero2.copy()
        out.c, out.guard_s_min, out.guard_reversal = c, s_acted, reversal
        out.velocity = (e2x + rdpx, e2y + rdpy)  # own velocity: the reference's true rate
        out.speed_mps, out.extra = s, (ax, ay)
        return out

    def hold(self, t_s: float, y: np.ndarray, target: Target, u: tuple[float, float],
             speed_mps: float, direction: tuple[float, float]) -> LawOutput:
        """The safe stop drives: the observer keeps running on e = y - r with b = the flat
        acceleration of (a, w) at speed s along d, a d + s w d_perp."""
        xi = self.observer.xi
        a, w = u
        s = speed_mps
        dx, dy = direction
        self._y_prev[0] = float(y[0]) - target.px
        self._y_prev[1] = float(y[1]) - target.py
        bx, by = a * dx - s * w * dy, a * dy + s * w * dx
        self._b_prev[0] = bx
        self._b_prev[1] = by
        self._m = (s, dx, dy, 0.0, 0.0)
        if s > TINY_SPEED:
            self._dir = (dx, dy)
        out = self._out
        out.u, out.e_hat, out.e2_hat = self._zero2, xi[0], xi[1]
        out.z1 = np.array(xi[2] if self._use_z else self._zero2)
        out.c, out.guard_s_min, out.guard_reversal = 0.0, False, False
        out.extra = (bx, by)
        return out

    def limited(self, u_applied: tuple[float, float]) -> None:
        """b = M(v_g) u_applied less the feedforward: the observer sees what the car did (and
        the telemetry's b, ``bx_mps2, by_mps2``, is that b)."""
        observed_b(self._b_prev, self._m, u_applied)
        self._out.extra = (float(self._b_prev[0]), float(self._b_prev[1]))

    def velocity(self, ref_dp: np.ndarray | None) -> tuple[float, float]:
        """e2_hat + r' (e2_hat alone when the reference stands still), m/s."""
        vx, vy = self.observer.xi[1].tolist()
        if ref_dp is not None:
            vx, vy = vx + float(ref_dp[0]), vy + float(ref_dp[1])
        return vx, vy

    def heading(self) -> tuple[float, float]:
        """The direction of the last M (its start: the reference's; a restart: the heading)."""
        return self._dir
