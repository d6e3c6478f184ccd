"""The least-squares polynomial fit of the delayed reference (``agents.delayed_reference``).

Normal equations (Hankel matrix of power sums, Cholesky) in plain Python on centred, scaled
time tau = (t - c) / s in [-1, 1]; the default cubic is unrolled. A numerically rank-deficient
fit lowers the degree. Positions in m, times in s.
"""

from __future__ import annotations

import math

_RANK_TOL = 1e-12  # Cholesky pivot below this fraction of the diagonal: rank deficient

Fit = tuple[float, float, list[float], list[float], float, float]  # c, inv_s, ax, ay, x0, y0


def _cholesky_solve_4(S: list[float], bx: list[float], by: list[float]
                      ) -> tuple[list[float], list[float]] | None:
    """:func:`_cholesky_solve` for degree 3 (4 x 4), unrolled on scalars (the default, hot path)."""
    s0, s1, s2, s3, s4, s5, s6 = S
    tol = _RANK_TOL
    if s0 <= 0.0:
        return None
    l00 = math.sqrt(s0)
    l10 = s1 / l00
    l20 = s2 / l00
    l30 = s3 / l00
    d = s2 - l10 * l10
    if d <= tol * s2:
        return None
    l11 = math.sqrt(d)
    l21 = (s3 - l20 * l10) / l11
    l31 = (s4 - l30 * l10) / l11
    d = s4 - l20 * l20 - l21 * l21
    if d <= tol * s4:
        return None
    l22 = math.sqrt(d)
    l32 = (s5 - l30 * l20 - l31 * l21) / l22
    d = s6 - l30 * l30 - l31 * l31 - l32 * l32
    if d <= tol * s6:
        return None
    l33 = math.sqrt(d)
    out = []
    for b0, b1, b2, b3 in (bx, by):
        z0 = b0 / l00
        z1 = (b1 - l10 * z0) / l11
        z2 = (b2 - l20 * z0 - l21 * z1) / l22
        z3 = (b3 - l30 * z0 - l31 * z1 - l32 * z2) / l33
        a3 = z3 / l33
        a2 = (z2 - l32 * a3) / l22
        a1 = (z1 - l21 * a2 - l31 * a3) / l11
        a0 = (z0 - l10 * a1 - l20 * a2 - l30 * a3) / l00
        out.append([a0, a1, a2, a3])
    return out[0], out[1]


def _cholesky_solve(S: list[float], bx: list[float], by: list[float], deg: int
                    ) -> tuple[list[float], list[float]] | None:
    """Solve the Hankel normal equations G a = b (G[i][j] = S[i + j]) for two right-hand sides.

    Returns (ax, ay) or None when G is numerically rank deficient.
    """
    if deg == 3:
        return _cholesky_solve_4(S, bx, by)
    m = deg + 1
    L = [[0.0] * m for _ in range(m)]
    for i in range(m):
        Li = L[i]
        for j in range(i + 1):
            Lj = L[j]
            acc = S[i + j]
            for k in range(j):
                acc -= Li[k] * Lj[k]
            if i == j:
                if acc <= _RANK_TOL * S[2 * i]:
                    return None
                Li[i] = math.sqrt(acc)
            else:
                Li[j] = acc / Lj[j]
    out = []
    for b in (bx, by):
        z = [0.0] * m
        for i in range(m):
            acc = b[i]
            Li = L[i]
            for k in range(i):
                acc -= Li[k] * z[k]
            z[i] = acc / Li[i]
        a = [0.0] * m
        for i in range(m - 1, -1, -1):
            acc = z[i]
            for k in range(i + 1, m):
                acc -= L[k][i] * a[k]
            a[i] = acc / L[i][i]
        out.append(a)
    return out[0], out[1]


def fit_samples(ts: list[float], xs: list[float], ys: list[float], i0: int, i1: int, deg: int,
         fallback_scale_s: float) -> Fit:
    """Least-squares polynomial of degree <= deg through samples i0..i1-1 (sorted, distinct t).

    Returns (c, inv_s, ax, ay, x0, y0): p(t) = (x0, y0) + sum_k (ax[k], ay[k]) tau^k with
    tau = (t - c) * inv_s.
    """
    t_first = ts[i0]
    t_last = ts[i1 - 1]
    c = 0.5 * (t_first + t_last)
    half = 0.5 * (t_last - t_first)
    inv_s = 1.0 / (half if half > 0.0 else fallback_scale_s)
    x0 = xs[i0]
    y0 = ys[i0]
    deg = min(deg, i1 - i0 - 1)
    while True:
        nm = 2 * deg + 1
        S = [0.0] * nm
        bx = [0.0] * (deg + 1)
        by = [0.0] * (deg + 1)
        if deg == 3:  # the default: unrolled
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = 0.0
            x_0 = x_1 = x_2 = x_3 = y_0 = y_1 = y_2 = y_3 = 0.0
            for i in range(i0, i1):
                u = (ts[i] - c) * inv_s
                x = xs[i] - x0
                y = ys[i] - y0
                u2 = u * u
                u3 = u2 * u
                s1 += u
                s2 += u2
                s3 += u3
                s4 += u2 * u2
                s5 += u2 * u3
                s6 += u3 * u3
                x_0 += x
                x_1 += u * x
                x_2 += u2 * x
                x_3 += u3 * x
                y_0 += y
                y_1 += u * y
                y_2 += u2 * y
                y_3 += u3 * y
            s0 = float(i1 - i0)
            S = [s0, s1, s2, s3, s4, s5, s6]
            bx = [x_0, x_1, x_2, x_3]
            by = [y_0, y_1, y_2, y_3]
        else:
            for i in range(i0, i1):
                u = (ts[i] - c) * inv_s
                x = xs[i] - x0
                y = ys[i] - y0
                pw = 1.0
                for k in range(nm):
                    S[k] += pw
                    if k <= deg:
                        bx[k] += pw * x
                        by[k] += pw * y
                    pw *= u
        sol = _cholesky_solve(S, bx, by, deg)
        if sol is not None:
            return c, inv_s, sol[0], sol[1], x0, y0
        deg -= 1  # rank deficient: lower the degree (deg 0 never fails: S[0] = n >= 1)


def poly_eval(fit: Fit, t: float) -> tuple[float, float, float, float]:
    """(x, y, dx, dy) of a fit at time t (s): m and m/s."""
    c, inv_s, ax, ay, x0, y0 = fit
    u = (t - c) * inv_s
    if len(ax) == 4:  # the default cubic, unrolled
        a0, a1, a2, a3 = ax
        b0, b1, b2, b3 = ay
        return (x0 + a0 + u * (a1 + u * (a2 + u * a3)), y0 + b0 + u * (b1 + u * (b2 + u * b3)),
                (a1 + u * (2.0 * a2 + u * 3.0 * a3)) * inv_s,
                (b1 + u * (2.0 * b2 + u * 3.0 * b3)) * inv_s)
    px = ax[-1]
    py = ay[-1]
    dx = 0.0
    dy = 0.0
    for k in range(len(ax) - 2, -1, -1):
        dx = dx * u + px
        dy = dy * u + py
        px = px * u + ax[k]
        py = py * u + ay[k]
    return x0 + px, y0 + py, dx * inv_s, dy * inv_s


def poly_accel(fit: Fit, t: float) -> tuple[float, float]:
    """(ddx, ddy) of a fit at time t (s): m/s^2 (0 for a fit of degree < 2)."""
    c, inv_s, ax, ay, _, _ = fit
    u = (t - c) * inv_s
    ddx = 0.0
    ddy = 0.0
    for k in range(len(ax) - 1, 1, -1):  # Horner on sum_k k (k - 1) a_k u^(k-2)
        ddx = ddx * u + k * (k - 1) * ax[k]
        ddy = ddy * u + k * (k - 1) * ay[k]
    s2 = inv_s * inv_s
    return ddx * s2, ddy * s2


__all__ = ["Fit", "fit_samples", "poly_accel", "poly_eval"]
