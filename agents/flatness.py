"""Eq. (11), (12), (18), (19): differential flatness of the unicycle with speed extension.

With the flat output p = (x, y), p' = v (cos theta, sin theta) and s = |p'| = |v|:

    p'' = M(p') u,  M(p') = [[x'/s, -y'], [y'/s, x']],  u = (a, w) = (v', w),   det M = s
    u = M_inv(p') p'',  M_inv(p') = [[x'/s, y'/s], [-y'/s^2, x'/s^2]]

Deviation: eq. (18) as extracted has -x' in the second row of M^-1; the correct row is
[-y', x'] / (x'^2 + y'^2) (equations.md, "Fixes").
M assumes forward motion (v > 0); :func:`guard_speed` keeps it away from s = 0.
"""

from __future__ import annotations

import math

import numpy as np


def _speed(v: np.ndarray) -> float:
    s = math.hypot(float(v[0]), float(v[1]))
    if not (s > 0.0 and math.isfinite(s)):
        raise ValueError(f"M: speed |v| must be finite and > 0, got v = {np.asarray(v).tolist()}")
    return s


def _components(v: np.ndarray) -> tuple[float, float, float]:
    """(x', y', s = |v|) of a velocity, m/s, checked finite and non-zero."""
    return float(v[0]), float(v[1]), _speed(v)


def M(v: np.ndarray) -> np.ndarray:
    """Eq. (12): p'' = M(v) (a, w); v = (x', y') in m/s, |v| > 0; shape (2, 2)."""
    vx, vy, s = _components(v)
    return np.array([[vx / s, -vy], [vy / s, vx]])


def M_inv(v: np.ndarray) -> np.ndarray:
    """Eq. (18), (19): (a, w) = M_inv(v) p''; v in m/s, |v| > 0; shape (2, 2).

    Deviation: second row [-y', x'] / s^2 (the text has -x').
    """
    vx, vy, s = _components(v)
    s2 = s * s
    return np.array([[vx / s, vy / s], [-vy / s2, vx / s2]])


def guard_speed(v: np.ndarray, s_min: float) -> tuple[np.ndarray, bool]:
    """Singularity guard: raise |v| to at least s_min, keeping its direction.

    Parameters
    ----------
    v : np.ndarray, shape (2,)
        Velocity used to build M, m/s.
    s_min : float
        Speed floor, m/s (> 0).

    Returns
    -------
    v_guarded : np.ndarray, shape (2,)
        v if |v| >= s_min, else v scaled to |v| = s_min ((s_min, 0) when v = 0).
    acted : bool
        True when the guard changed v.
    """
    if not (s_min > 0.0 and math.isfinite(s_min)):
        raise ValueError(f"guard_speed: s_min must be finite and > 0, got {s_min!r}")
    vx, vy = float(v[0]), float(v[1])
    s = math.hypot(vx, vy)
    if not math.isfinite(s):
        raise ValueError(f"guard_speed: v must be finite, got {[vx, vy]}")
    if s >= s_min:
        return np.array([vx, vy]), False
    return np.array(guard_speed_xy(vx, vy, s, s_min)), True


def guard_speed_xy(
    vx: float, vy: float, s: float, s_min: float,
    fallback: tuple[float, float] = (1.0, 0.0), tiny: float = 0.0,
) -> tuple[float, float]:
    """The singularity guard on scalars (the control laws' hot path): v scaled to |v| = s_min.

    Call only when ``s = |v| < s_min``. A v with no usable direction (``s <= tiny``) becomes
    ``s_min fallback``. :func:`guard_speed` is this with ``fallback = (1, 0)``, ``tiny = 0``.
    """
    if s > tiny:
        k = s_min / s
        return vx * k, vy * k
    return fallback[0] * s_min, fallback[1] * s_min


def u_from_flat(vx: float, vy: float, s: float, ax: float, ay: float) -> np.ndarray:
    """Eq. (18), (19) written out: u = (a, w) = M_inv(v) (ax, ay), with s = |v| given, m/s.

    ``((vx ax + vy ay) / s, (vx ay - vy ax) / s^2)``: the same values as ``M_inv(v) @ a`` up to
    round-off, in the arithmetic the leader and the follower have always used.
    """
    return np.array([(vx * ax + vy * ay) / s, (vx * ay - vy * ax) / (s * s)])


TINY_SPEED = 1e-12  # m/s: below this a velocity has no usable direction


def direction_or(vx: float, vy: float, current: tuple[float, float]) -> tuple[float, float]:
    """The unit vector of (vx, vy) m/s, or ``current`` when it has no usable direction."""
    s = math.hypot(vx, vy)
    if s > TINY_SPEED and math.isfinite(s):
        return vx / s, vy / s
    return current


def flat_from_u(a: float, w: float, s: float, dx: float, dy: float) -> tuple[float, float]:
    """Eq. (18) the other way: M(v) u = a d + s w d_perp for v = s d (d a unit vector), m/s^2."""
    return a * dx - s * w * dy, a * dy + s * w * dx


def flat_to_state(
    p: np.ndarray, dp: np.ndarray, ddp: np.ndarray
) -> tuple[float, float, float, float]:
    """Eq. (11): state and input from the flat output and its derivatives.

    theta = atan2(y', x'), v = |p'|, w = (x' y'' - y' x'') / s^2, a = (x' x'' + y' y'') / s.

    Parameters
    ----------
    p : np.ndarray, shape (2,)
        Position, m (not needed for the result; kept for symmetry with :func:`state_to_flat`).
    dp : np.ndarray, shape (2,)
        Velocity, m/s, |dp| > 0.
    ddp : np.ndarray, shape (2,)
        Acceleration, m/s^2.

    Returns
    -------
    tuple[float, float, float, float]
        (theta rad, v m/s, w rad/s, a m/s^2); forward motion (v > 0).
    """
    if np.asarray(p).shape != (2,):
        raise ValueError("flat_to_state: p must have shape (2,)")
    s = _speed(dp)
    dx, dy = float(dp[0]), float(dp[1])
    ddx, ddy = float(ddp[0]), float(ddp[1])
    theta = math.atan2(dy, dx)
    w = (dx * ddy - dy * ddx) / (s * s)
    a = (dx * ddx + dy * ddy) / s
    return theta, s, w, a


def state_to_flat(
    state: np.ndarray, u: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat output and derivatives from the state (x, y, theta, v) and input u = (a, w).

    p = (x, y), p' = v (cos theta, sin theta),
    p'' = a (cos theta, sin theta) + v w (-sin theta, cos theta) (= M(p') u when v > 0).

    Returns
    -------
    tuple of three np.ndarray, shape (2,) each
        (p m, p' m/s, p'' m/s^2).
    """
    x, y, theta, v = (float(q) for q in state)
    a, w = float(u[0]), float(u[1])
    c, s = math.cos(theta), math.sin(theta)
    return (
        np.array([x, y]),
        np.array([v * c, v * s]),
        np.array([a * c - v * w * s, a * s + v * w * c]),
    )


def observed_b(b: np.ndarray, m: tuple[float, float, float, float, float],
               u: tuple[float, float]) -> None:
    """b <- M(v) u - off in place, for m = (s, dx, dy, off_x, off_y) with v = s d: the observer's
    input of a tick whose input u = (a, w) the plant limited, through the tick's M (``off`` the
    part of M u that the law's b leaves out: a feedforward, the reference's acceleration)."""
    s, dx, dy, ox, oy = m
    bx, by = flat_from_u(u[0], u[1], s, dx, dy)
    b[0], b[1] = bx - ox, by - oy
