"""The true value of what a GPI observer estimates, where the car's true state is known.

A car's plant is simulated (in one process, and in each car process on the virtual clock), so
what its GPI observer (eq. (7), ``agents/laws/gpi.py``) estimates can be computed exactly and
recorded beside the estimate (columns :data:`TRUTH_COLUMNS`, after the law's own). The observer
runs, per axis, on e = y - r (r: the reference it subtracts, 0 for the leader's
``observer_on = "position"``) with the model

    e1' = e2 + ...,   e2' = b + z1 + ...                                   eq. (7), (25)

so, with p, v the car's true position and velocity (the plant's state),

    e1_true = p - r,    e2_true = v - r',    z1_true = mean of (e'' - b) over the tick's hold
                                                     = (v(t_k + dt) - v(t_k)) / dt - r''_mean - b

z1 is the lumped term of equations.md: everything in e'' that the known input term b does not
carry. b is held over the tick (and so is the input), while the car's flat acceleration
p'' = M(p') u turns with it: the instantaneous e'' - b is a sawtooth of about dt/2 times the
jerk around its mean, which the observer (poles near -20 rad/s) averages. Its truth is
therefore the mean over the hold, the constant that carries e2_true from t_k to t_k + dt (on
the paper's circle 20 times closer to the estimate than the value at t_k). r''_mean is the
reference's mean acceleration over the hold: for the follower (eq. (22)-(25)) the fit's
p''_{k-1} at t_k - T + dt/2 (the ZOH-exact mean of a quadratic), with r = p_{k-1}(t - T)
reconstructed (the catch-up's r + D while one lasts) and r' its fit's velocity; while the
reference is held (the point stands still) r' = r''_mean = 0, so e2_true = v. b is then the
law's a_vec (the feedback part only with the acceleration feed-forward). For the leader on the
tracking error r = p* (+ the restart's catch-up D), r''_mean = (p*'(t_k + dt) - p*'(t_k)) / dt
(+ D'') and b = a_vec - p*''; on the position r = 0 and b = a_vec. b is the law's own (columns
``bx_mps2, by_mps2``). e1 and e2 are those of the state at the start of the tick (the telemetry
row's).

A law other than the two GPI laws records no truth (:func:`truth_columns` is empty).
"""

from __future__ import annotations

import math

from agents.controller import Controller, Target
from agents.laws.gpi import GPIFollowerLaw, GPILeaderLaw
from linklog.column import Column, column_names

TRUTH_SCHEMA: tuple[Column, ...] = (
    Column("e1x_true", "m", "true value of the observer's e1 estimate (e1x_hat), x"),
    Column("e1y_true", "m", "true value of the observer's e1 estimate (e1y_hat), y"),
    Column("e2x_true", "m/s", "true value of the observer's e2 estimate (e2x_hat), x"),
    Column("e2y_true", "m/s", "true value of the observer's e2 estimate (e2y_hat), y"),
    Column("z1x_true", "m/s^2", "true value of the lumped term z1 estimates (z1x), x"),
    Column("z1y_true", "m/s^2", "true value of the lumped term z1 estimates (z1y), y"),
)
TRUTH_COLUMNS: tuple[str, ...] = column_names(TRUTH_SCHEMA)
NAN_TRUTH: tuple[float, ...] = (math.nan,) * len(TRUTH_COLUMNS)


def has_truth(law: object) -> bool:
    """The law (an instance or its class) has an observer whose truth this module computes
    (the GPI laws)."""
    cls = law if isinstance(law, type) else type(law)
    return issubclass(cls, GPILeaderLaw | GPIFollowerLaw)


def truth_columns(law: object) -> tuple[str, ...]:
    """:data:`TRUTH_COLUMNS` for a GPI law, else none."""
    return TRUTH_COLUMNS if has_truth(law) else ()


def truth_schema(law: object) -> tuple[Column, ...]:
    """:data:`TRUTH_SCHEMA` for a GPI law, else none."""
    return TRUTH_SCHEMA if has_truth(law) else ()


def observer_truth(law: Controller, state: tuple[float, float, float, float],
                   velocity_next: tuple[float, float], dt_s: float, target: Target,
                   b: tuple[float, float], ref_acceleration: tuple[float, float],
                   held: bool = False) -> tuple[float, ...]:
    """(e1x, e1y, e2x, e2y, z1x, z1y)_true of one tick (module docstring).

    Parameters
    ----------
    law : the car's GPI law (its role and, for the leader, ``observer_on``).
    state : the true (x m, y m, theta rad, v m/s) at t_k.
    velocity_next : the true velocity (m/s) at t_k + dt_s, the end of the hold.
    dt_s : the hold, s.
    target : the tick's ``Target`` as the law saw it.
    b : the observer's known input term of the tick, m/s^2 (the law's ``bx_mps2, by_mps2``).
    ref_acceleration : the reference's mean acceleration over the hold, m/s^2, without the
        catch-up's D'' (the ``Target``'s ``offset_dd`` is added here).
    held : a follower's reference is held (the point stands still; also in the safe stop,
        whose ``Target`` does not say so).
    """
    x, y, th, v = state
    vx, vy = v * math.cos(th), v * math.sin(th)
    mean_ax = (velocity_next[0] - vx) / dt_s
    mean_ay = (velocity_next[1] - vy) / dt_s
    if isinstance(law, GPILeaderLaw) and law.cfg.leader.observer_on == "position":
        rx = ry = rdx = rdy = rddx = rddy = 0.0
    elif held:
        rx, ry = target.px, target.py
        rdx = rdy = rddx = rddy = 0.0
    else:
        rx, ry, rdx, rdy = target.px, target.py, target.dpx, target.dpy
        rddx = ref_acceleration[0] + target.offset_ddx
        rddy = ref_acceleration[1] + target.offset_ddy
    return (x - rx, y - ry, vx - rdx, vy - rdy, mean_ax - rddx - b[0], mean_ay - rddy - b[1])


__all__ = ["NAN_TRUTH", "TRUTH_COLUMNS", "TRUTH_SCHEMA", "has_truth", "observer_truth",
           "truth_columns", "truth_schema"]
