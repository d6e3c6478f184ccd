"""The control-law protocol: what a law computes each tick, and what it leaves to the runtime.

A law (``Controller``) turns, at each control tick t_k with hold dt, the car's measured position
y_k (m, shape (2,)) and the reference of the tick (``Target``: the leader's p*(t_k), a
follower's reconstructed p_{k-1}(t_k - T), with the derivatives the law asks for) into the
car's inputs u_k = (a m/s^2, w rad/s) (``LawOutput``). It owns its own state (its observer, its
clutch) and its telemetry columns (``columns``, written after the runtime's).

The runtime (``agents/leader.py``, ``agents/follower.py``, ``agents/car.py``) does everything else,
for every law: it evaluates the reference, applies the catch-up after an outage or a restart
(``agents/outage.py``: the ``Target`` then holds the shifted reference r + D), decides the
follower's stale/rest policy and drives the safe stop, re-engages the law after a frozen
computer, counts the guards the law flags, applies the actuator limits, judges divergence and
records the telemetry. What the law is told, and when:

=================  ===========================================================================
``start``          engage at t0 on the measurement (the observer starts at the measured error)
``advance``        every tick, first: the time is now t_k (integrate the observer over the
                   interval that ended, with the held input)
``control``        the runtime tracks: compute u_k
``hold``           the runtime drives the car instead (the safe stop): observe the input it
                   applied, as (a, w) at speed s along the direction d
``limited``        the plant's limits changed this tick's input: the observer takes the input
                   applied, not the one computed (anti-windup: a disturbance estimate must not
                   absorb a saturation)
``resync``         the computer was frozen: do not integrate over the gap; the car's odometry
                   (velocity, heading) replaces the law's own estimate
``restart``        the runtime has put the reference onto the car (a catch-up): re-engage at
                   zero tracking error, with the car's velocity
``velocity``       the law's estimate of the car's own velocity now (the safe stop reads it)
``heading``        the law's heading estimate, a unit vector (the safe stop's fallback)
=================  ===========================================================================

A law keeps the per-tick call cheap: ``control`` reads floats from the ``Target`` the runtime
reuses every tick and may return the same ``LawOutput`` object every tick (only its ``u`` must
be a new array: the runtime may change it). ``agents.laws.base.EstimatingLaw`` implements
everything but the command for a law that needs only an estimate of its own position, velocity
and heading; the GPI laws (``agents/laws/gpi.py``) implement the protocol directly.
"""

from __future__ import annotations

import math
from typing import ClassVar, Protocol

import numpy as np

_NAN2 = (math.nan, math.nan)


class Target:
    """The reference of one control tick, as the runtime hands it to a law (one object per car,
    refilled every tick: read it during the call, do not keep it).

    Attributes
    ----------
    p, dp : np.ndarray, shape (2,)
        The reference as the telemetry records it, m and m/s: the leader's p*(t), a follower's
        p_{k-1}(t - T) (plus the catch-up offset D while one lasts).
    px, py, dpx, dpy : float
        What the law tracks, m and m/s: the reference plus the catch-up offset D, D'.
    ddpx, ddpy : float
        The reference's acceleration, m/s^2, without the catch-up's D'' (NaN unless the law
        asked for it, ``Controller.needs_acceleration``): the leader's p*''(t); a follower's
        fit p''_{k-1} at t - T + dt/2 (the mean over the hold of a quadratic).
    offset_ddx, offset_ddy : float
        D'' of the catch-up, m/s^2 (0 without one): the tracked reference's acceleration is
        ddp + offset_dd.
    shifted : bool
        A catch-up offset D is active this tick.
    held : bool
        A follower's reference is held past the extrapolation horizon: the point stands still
        (dp is the fit's velocity there, not the point's motion).
    interior : bool
        The reference comes from samples on both sides of its time (not stale, not
        extrapolated; always True for the leader).
    no_speed_up : bool
        The outage rule (``agents/follower.py``): do not command a > 0 this tick (the runtime
        clips a positive a to 0 after the call).
    """

    __slots__ = ("p", "dp", "px", "py", "dpx", "dpy", "ddpx", "ddpy", "offset_ddx",
                 "offset_ddy", "shifted", "held", "interior", "no_speed_up")

    def __init__(self) -> None:
        self.p = np.zeros(2)
        self.dp = np.zeros(2)
        self.px = self.py = self.dpx = self.dpy = 0.0
        self.ddpx = self.ddpy = math.nan
        self.offset_ddx = self.offset_ddy = 0.0
        self.shifted = False
        self.held = False
        self.interior = True
        self.no_speed_up = False

    def set_reference(self, p: np.ndarray, dp: np.ndarray) -> Target:
        """Refill for a new tick: the reference (p, dp arrays) tracked as recorded, no catch-up,
        no acceleration, not held, interior, no outage rule."""
        self.p, self.dp = p, dp
        self.px, self.py = p.tolist()
        self.dpx, self.dpy = dp.tolist()
        self.ddpx = self.ddpy = math.nan
        self.offset_ddx = self.offset_ddy = 0.0
        self.shifted = self.held = self.no_speed_up = False
        self.interior = True
        return self


class LawOutput:
    """What a law returns each tick (a law may reuse one object; ``u`` must be new each tick).

    Attributes
    ----------
    u : np.ndarray, shape (2,)
        Commanded (a m/s^2, w rad/s), held over the tick.
    e_hat, e2_hat, z1 : np.ndarray, shape (2,)
        The telemetry's estimate columns (``e1x_hat .. z1y``): the GPI observer's rows e1, e2,
        z1 (eq. (7)); a law without them reports what it has or NaN.
    c : float
        The law's clutch value in [0, 1] (1 for a law without a clutch).
    guard_s_min : bool
        The law's singularity guard acted (GPI: the speed M is built from was raised to s_min).
    guard_reversal : bool
        The motion the law assumes or commands points backwards along the reference.
    velocity : (float, float)
        The law's estimate of the car's own velocity this tick, m/s (the safe stop's entry speed
        and heading, ``agents/outage.py``).
    speed_mps : float
        The speed the command assumes, m/s (with w, the curvature the safe stop keeps).
    extra : tuple of float
        The values of the law's own ``columns``, in order.
    """

    __slots__ = ("u", "e_hat", "e2_hat", "z1", "c", "guard_s_min", "guard_reversal",
                 "velocity", "speed_mps", "extra")

    def __init__(self, u: np.ndarray | None = None) -> None:
        nan2 = np.full(2, math.nan)
        self.u = np.zeros(2) if u is None else u
        self.e_hat, self.e2_hat, self.z1 = nan2, nan2, nan2
        self.c = 1.0
        self.guard_s_min = False
        self.guard_reversal = False
        self.velocity: tuple[float, float] = _NAN2
        self.speed_mps = math.nan
        self.extra: tuple[float, ...] = ()


class Controller(Protocol):
    """A control law of one car (module docstring; pure: no clock, no I/O).

    Attributes
    ----------
    columns : tuple of str
        The law's own telemetry columns (``LawOutput.extra``), after the runtime's
        (``agents.car.TELEMETRY_COLUMNS``); names with their unit suffix. A law may also
        declare them as ``schema``, a tuple of ``linklog.column.Column`` (unit, meaning,
        dtype), which the run directory's ``meta.json`` shows; undeclared, a column is float64
        without a unit.
    needs_acceleration : bool
        The runtime fills ``Target.ddpx, ddpy`` (a follower: from the reconstruction fit).
    """

    columns: ClassVar[tuple[str, ...]]
    needs_acceleration: bool

    def start(self, t_s: float, y: np.ndarray, target: Target) -> None:
        """Engage at t_s (s) on the measured position y (m, (2,)) and the tick's reference."""

    def advance(self, t_s: float) -> None:
        """The tick time is now t_s, s (first call of every tick; before ``control``/``hold``)."""

    def control(self, t_s: float, dt_s: float, y: np.ndarray, target: Target) -> LawOutput:
        """u_k for tick t_s (s), held for dt_s (s), from y (m, (2,)) and the reference."""
        ...

    def hold(self, t_s: float, y: np.ndarray, target: Target, u: tuple[float, float],
             speed_mps: float, direction: tuple[float, float]) -> LawOutput:
        """The runtime applies u = (a, w) at speed_mps along the unit vector direction this
        tick (the safe stop); the estimates for the telemetry (``LawOutput.u`` is ignored)."""
        ...

    def limited(self, u_applied: tuple[float, float]) -> None:
        """The plant applied u_applied = (a m/s^2, w rad/s), not this tick's ``control`` or
        ``hold`` input (a limit acted): the observer's input b for the interval is that of
        u_applied, through the same M as the tick's."""

    def resync(self, t_s: float, y: np.ndarray, velocity: tuple[float, float],
               heading_rad: float) -> None:
        """The computer was frozen until t_s (s): no integration over the gap; the measured
        position y (m, (2,)) and the car's odometry, velocity (m/s) and heading (rad), replace
        the law's own estimates."""

    def restart(self, t_s: float, y: np.ndarray, velocity: tuple[float, float],
                heading_rad: float | None) -> None:
        """Re-engage at t_s (s) at zero tracking error: the runtime has put the reference onto
        the car (position y m, velocity m/s); heading_rad (rad) sets the law's heading estimate
        (None: keep its own)."""

    def velocity(self, ref_dp: np.ndarray | None) -> tuple[float, float]:
        """The car's own velocity as the law estimates it now, m/s; ref_dp (m/s, (2,)): the
        reference's velocity an estimate relative to the reference adds (None: the reference
        stands still)."""
        ...

    def heading(self) -> tuple[float, float]:
        """The law's heading estimate, a unit vector."""
        ...
