"""The leader's runtime: p*(t), the catch-up after a restart or a frozen computer, for any law.

``LeaderController(cfg, reference, law)`` runs a control law (``agents.controller.Controller``;
default: the paper's eq. (13)-(15), ``agents.laws.gpi.GPILeaderLaw``) on the leader's reference
p*(t) (``agents/references.py``, exact derivatives). Each tick it evaluates p*(t_k), hands the law
the tick's ``Target`` and counts the guards the law flags; everything the law computes is in
``agents/laws/``.

Restart (``start_at_rest``, a ``[[faults]] kind = "restart"`` of the leader): the new computer
finds the car standing still where the old one died, and p*(t) has moved on. The law tracks
r_c = p* + D, the catch-up offset of ``agents/outage.py`` (the follower's, with the same bound
``follower.catchup_accel_mps2``), started with D''(t0) so that r_c leaves forward along the car's
heading; the ``Target``'s acceleration is p*'' and its ``offset_dd`` is D''. The telemetry's
reference columns stay p*(t); the divergence check adds ``catchup_offset``. A frozen computer
(``resync``) re-engages the same way from the car's odometry.

Per-tick ordering: ``agents/laws/gpi.py`` (module docstring); every law sees the same calls.
"""

from __future__ import annotations

import math

import numpy as np

from agents.config import CarConfig
from agents.control_output import (
    MODE_TRACK,
    ControlOutput,
    GuardCounters,
    step_input,
)
from agents.controller import Controller, Target
from agents.delayed_reference import DelayedReference
from agents.laws import make_law
from agents.outage import CatchUp, start_accel
from agents.references import Reference


class LeaderController:
    """The leader's runtime around its law (pure: no clock, no I/O).

    Parameters
    ----------
    cfg : CarConfig
        role "leader"; uses ``follower.catchup_accel_mps2`` and ``catchup_speed_mps`` (the
        restart's catch-up bounds) besides what its law reads.
    reference : Reference
        p*(t), evaluated at the run time t_s passed to :meth:`step`.
    law : Controller or None
        The control law (None: ``agents.laws.make_law(cfg)``, the one ``cfg.controller`` names).

    Attributes
    ----------
    law : Controller
    guards : GuardCounters
    catchup_offset : (float, float)
        (Dx, Dy) the law tracked on top of p* at the last tick, m.
    """

    def __init__(self, cfg: CarConfig, reference: Reference,
                 law: Controller | None = None) -> None:
        if cfg.role != "leader":
            raise ValueError(f"LeaderController needs role 'leader', got {cfg.role!r}")
        if law is None:
            law = make_law(cfg)
        self.cfg = cfg
        self.reference = reference
        self.law = law
        self.guards = GuardCounters()
        self._needs_acc = bool(law.needs_acceleration)
        self._target = Target()
        self._started = False
        # Restart (start_at_rest): the catch-up onto p* with the follower's bound (one option)
        self._catchup_accel = float(cfg.follower.catchup_accel_mps2)
        self._catchup_speed = float(cfg.follower.catchup_speed_mps)
        self._catchup: CatchUp | None = None
        self.catchup_offset = (0.0, 0.0)  # (Dx, Dy) the law added to p* at the last tick, m
        self._rest_heading: float | None = None

    @property
    def started(self) -> bool:
        """True after :meth:`start` (or its restart variants)."""
        return self._started

    @property
    def target(self) -> Target:
        """The ``Target`` of the last tick, as the law saw it (refilled every tick)."""
        return self._target

    @property
    def catchup(self) -> CatchUp | None:
        """The restart's catch-up while it lasts (None otherwise)."""
        return self._catchup

    # ------------------------------------------------------------------ engagement
    def engage(self, t_s: float, y_meas: np.ndarray, ref: DelayedReference | None = None
               ) -> None:
        """First tick: :meth:`start`, or :meth:`start_at_rest` after :meth:`restart_at`."""
        if self._rest_heading is None:
            self.start(t_s, y_meas)
        else:
            self.start_at_rest(t_s, y_meas, self._rest_heading)

    def restart_at(self, t_s: float, heading_rad: float, position: np.ndarray) -> None:
        """A restarted car standing still: engage at its first tick, on that tick's measurement
        (:meth:`start_at_rest`)."""
        self._rest_heading = float(heading_rad)

    def start(self, t_s: float, y_meas: np.ndarray) -> None:
        """Engage at t0 = t_s (s) on the measured position y_meas (m, shape (2,))."""
        y = np.asarray(y_meas, dtype=np.float64)
        if y.shape != (2,) or not np.all(np.isfinite(y)):
            raise ValueError("LeaderController.start: y_meas must be finite, shape (2,)")
        if not math.isfinite(t_s):
            raise ValueError(f"LeaderController.start: t_s must be finite, got {t_s!r}")
        ref = self.reference.evaluate(t_s)
        self.law.start(float(t_s), y, self._target.set_reference(ref.p, ref.dp))
        self._started = True

    def resync(self, t_s: float, y_meas: np.ndarray, velocity: np.ndarray,
               heading_rad: float, ref: DelayedReference | None = None) -> None:
        """Re-engage after the car's computer was frozen (``agents.car.Car.tick``): the car kept
        driving under the held input, so the law's estimates are stale and it may be far from
        p*. As :meth:`start_at_rest`, but from the car's velocity (m/s, shape (2,), its
        odometry): the law tracks r_c = p* + D with D(t0) = y - p*(t0), D'(t0) = velocity -
        p*'(t0), D''(t0) = 0, within the catch-up bounds, and restarts at zero error on r_c."""
        y = np.asarray(y_meas, dtype=np.float64)
        v = np.asarray(velocity, dtype=np.float64)
        if y.shape != (2,) or v.shape != (2,) or not (np.all(np.isfinite(y))
                                                      and np.all(np.isfinite(v))):
            raise ValueError("LeaderController.resync: y_meas and velocity must be finite (2,)")
        r = self.reference.evaluate(t_s)
        self._catchup = CatchUp.plan(t_s, y - r.p, v - np.asarray(r.dp), self._catchup_accel,
                                     speed_max_mps=self._catchup_speed)
        vel = (float(v[0]), float(v[1]))
        self.law.resync(float(t_s), y, vel, float(heading_rad))
        self.law.restart(float(t_s), y, vel, float(heading_rad))
        self._started = True

    def start_at_rest(self, t_s: float, y_meas: np.ndarray, heading_rad: float) -> None:
        """Engage a restarted leader standing still at y_meas (m) with heading_rad (rad) at
        t0 = t_s: its reference p* has moved on while its computer was down. The law tracks
        r_c = p* + D, the catch-up of ``agents.outage.CatchUp`` with D(t0) = y - p*(t0),
        D'(t0) = -p*'(t0) (the car is at rest), D''(t0) such that r_c''(t0) points forward
        along the heading (``agents.outage.start_accel``: a car at rest can only leave that
        way), |D''| <= ``follower.catchup_accel_mps2`` and |D'| <= ``follower.catchup_speed_mps``
        (the same bounds as a follower's catch-up). The law restarts at zero error on r_c with
        the car at rest; after the catch-up, r_c = p*.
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
        self.law.restart(float(t_s), y, (0.0, 0.0), float(heading_rad))
        self._started = True

    def predecessor_alive(self, alive: bool) -> None:
        """A leader follows no car: nothing to do."""

    # ------------------------------------------------------------------------ tick
    def step(self, t_s: float, dt_s: float, y_meas: np.ndarray,
             ref: DelayedReference | None = None,
             ref_accel: tuple[float, float] | None = None) -> ControlOutput:
        """One control tick.

        Parameters
        ----------
        t_s : float
            Tick time t_k, s (strictly increasing).
        dt_s : float
            Planned hold of u_k, s (> 0).
        y_meas : np.ndarray, shape (2,)
            Measured position at t_k, m.
        ref, ref_accel
            Unused (a follower's reconstructed reference); the leader evaluates p*(t_k).

        Returns
        -------
        ControlOutput
            u_k = (a m/s^2, w rad/s), the law's estimates, p*(t_k), the guard flags.
        """
        y = step_input("LeaderController", self._started, dt_s, y_meas)
        law = self.law
        law.advance(t_s)
        r = self.reference.evaluate(t_s)
        tg = self._target.set_reference(r.p, r.dp)
        if self._needs_acc:
            tg.ddpx, tg.ddpy = float(r.ddp[0]), float(r.ddp[1])
        cu = self._catchup
        if cu is not None:  # a restart's catch-up: track r_c = p* + D
            if cu.done(t_s):
                self._catchup, self.catchup_offset = None, (0.0, 0.0)
            else:
                dx, dy, ddx, ddy = cu.offset(t_s)
                fx, fy = cu.accel(t_s)
                tg.px, tg.py, tg.dpx, tg.dpy = tg.px + dx, tg.py + dy, tg.dpx + ddx, tg.dpy + ddy
                tg.offset_ddx, tg.offset_ddy = fx, fy
                tg.shifted = True
                self.catchup_offset = (dx, dy)
        out = law.control(t_s, dt_s, y, tg)
        if out.guard_s_min:
            self.guards.s_min += 1
        if out.guard_reversal:
            self.guards.reversal += 1
        return ControlOutput(
            u=out.u, e_hat=out.e_hat, e2_hat=out.e2_hat, z1=out.z1, ref_p=r.p, ref_dp=r.dp,
            c=out.c, mode=MODE_TRACK, guard_s_min=out.guard_s_min,
            guard_reversal=out.guard_reversal, shifted=tg.shifted, extra=out.extra,
        )
